"""Tracking: localization, filters, track lifecycle and the tracking pipeline."""
