"""Off-street car parks: counts read from the cities' DATEX II publications.

``datex`` reads a DATEX II table publication and its status publication (2.0 German MDM
facility tables, 2.3 parking tables) into validated ``CarParkRecord``s, refusing each bad
record with a reason; ``cli`` is ``parkwise carparks``.
"""
