"""What every Parkwise service runs on: the bus port, the service skeleton, the clock,
logging and settings."""
