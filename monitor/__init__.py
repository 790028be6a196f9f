"""rlguard monitor: the online detector, pure (numpy; scikit-learn and torch for fitting only).

- `features`: the column layout `s..., a..., s'..., r` (`TransitionLayout`), optional `Scaling`.
- `partition`: Algorithm 1's k-means partition, eq. 6 radii, exact nearest-centroid search, and
  the one checksummed partition file (scores, references, calibrated detectors, `meta`).
- `scores`: per-step scores fitted on the partition's rows: `centroid` (the paper's distance),
  `mahalanobis` (each cluster's own shape), `dynamics` (a forward-model residual),
  `displacement` (a grid's move set and lattice), and the pooled `physics` and `combined`.
- `conformal`: clean references (split-conformal p-values, stratified by centroid distance),
  episode thresholds for a false-halt rate, Clopper-Pearson intervals.
- `rules`: the rule registry (`step`, `window-N`, `cusum-A`, `page-hinkley-A`, `paper`), online
  and batch with identical results.
- `detector`: `Detector(partition, "<score>/<rule>")`: `stream()` for a live run,
  `score_episodes` for a recording; the same arithmetic.
- `fitting`: `fit_monitor`, what `rlguard fit` runs: fit, reference, calibrate, and choose the
  deployed detector on `synthetic` perturbations of clean episodes.
- `splits`: clean data split by whole episodes.
"""
