"""Channel calibration: P0, gamma and per-sensor offsets fitted to RSSI at known range.

- ``fit``: ``fit_channel``, the batch fit (robust, censored at the detection threshold);
- ``survey``: ``survey_calibration``, the fit from sensor-to-sensor RSSI;
- ``online``: ``OnlineChannelCalibrator``, the refit from live (position, report) pairs;
- ``scheduler``: ``CalibrationScheduler``, when to refit and when the fit takes over.
"""

from services.tracking.calibration.fit import ChannelFit, fit_channel
from services.tracking.calibration.online import OnlineChannelCalibrator
from services.tracking.calibration.survey import survey_calibration

__all__ = ["ChannelFit", "OnlineChannelCalibrator", "fit_channel", "survey_calibration"]
