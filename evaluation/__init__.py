"""rlguard evaluation: the offline harness around the online detector in `monitor/`.

- `paper_data`: the authors' text format (reader); `export`: our simulators' transitions
  written in it (`rlguard simulate-data`).
- `harness`: the `rlguard paper-data` run: fit, calibrate and choose exactly as `rlguard fit`
  does (`rlguard.monitor.fitting`), then score clean test episodes and attack files with the same
  `rlguard.monitor.detector.Detector` the monitor node serves.
- `metrics`: per-step TPR/FPR, AUC, ROC, per-episode detection, false halts, delay.
- `elbow`: distortion vs k (Section 6.5); `plots`: ROC, elbow, score streams.
"""
