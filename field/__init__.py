"""The field side: simulated vehicles and sensors, the live feed, recorded traffic and its
replay, and generated sites. Nothing here is a Parkwise service; it plays the devices."""
