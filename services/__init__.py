"""Parkwise services."""
