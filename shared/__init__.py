"""Parkwise wire contracts and the site model shared by every service."""
