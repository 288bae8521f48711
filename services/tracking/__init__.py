"""Tracking: reports located (``localization``), followed by a motion model (``motion``) over
the track lifecycle (``pipeline``), the channel self-calibrated (``calibration``); the
``tracker`` composes them and the ``service`` runs it per shard."""
