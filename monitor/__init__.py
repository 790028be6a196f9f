"""rlguard monitor: the clustering-based detector, pure (numpy, scikit-learn, matplotlib).

- `features`: the column layout `s..., a, s'..., r` (`TransitionLayout`), optional `Scaling`.
- `partition`: Algorithm 1 (`fit_partition`), eq. 6 radii, exact scoring, the partition file.
- `rules`: alarm rules (`paper` = eq. 6, `calibrated` global threshold, quantile, mean + c*std).
- `detector`: `Detector(partition, rule)`: `score_one` for a live stream, `score_batch` for a file.
- `sequential`: CUSUM and Page-Hinkley over Gamma^C (eq. 7), calibrated for false halts.
- `metrics`: per-step TPR/FPR, AUC, ROC, per-episode detection, false halts, delay.
- `paper_data`: the authors' text format; `evaluation`: the `rlguard paper-data` run.
- `elbow`: distortion vs k (Section 6.5); `plots`: ROC, elbow and Gamma^C figures.
"""
