"""Calibration: loading runs on the micro plant -> fitted MFD/NTM -> a calibration file."""
