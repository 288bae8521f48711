"""The parking service: spot occupancy, zone counts, guidance and panels.

The pure core (no database, bus or web import) is ``occupancy`` (spot states from sensor
reports and operator actions), ``zones`` (zone and site counts, DATEX II-style status and
trend) and ``guidance`` (best free spot by driving distance, holds, panels). The adapters
(persistence, bus) translate at the edge and call into it.
"""
