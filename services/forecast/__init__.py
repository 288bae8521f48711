"""Forecasts of free spaces in car parks, 15 minutes to hours ahead, with an 80 % interval.

The pipeline, each stage a module:

- ``data``: ``META.csv`` and ``FREE.csv`` (plain or gzip) read into numpy arrays;
- ``faults``: gaps, stuck feeds, closures and counts above capacity, flagged slot by slot
  from the past only and reported as typed records;
- ``timeline``: the local calendar of each slot (day, time of day, weekday or holiday);
- ``profile``: each place's robust weekday x time-of-day profile of recent weeks;
- ``model``: the profile plus the recent deviation, faded by coefficients learned per
  place, horizon and hour; ``Forecaster`` runs it online;
- ``baselines``: persistence, the seasonal naive and the 3-week mean with the last 2 h's
  deviation;
- ``backtest``: the model fitted before a start and run forward, written as FORECASTS.csv;
- ``cli``: ``parkwise forecast backtest`` and ``parkwise forecast faults``.

Nothing here imports the bus, the database or the web layer.
"""
