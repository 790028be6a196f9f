"""Per-domain statistics of the shipped victims, measured on clean rollouts.

Written by `python -m simulators.attacks.stats` (do not edit by hand): `state_std` scales the
gradient attacks' L-inf ball; `qvalue_threshold` and `st_threshold` are the Q-value and
strategically-timed triggers (the paper's 1.4 and 0.3 fit its own victims' Q scales, not ours;
`clean_q14_fire_fraction`, `clean_st_fire_fraction` say how often those would fire), set at the
median of clean steps.
"""

from __future__ import annotations

DOMAIN_STATS: dict[str, dict[str, object]] = {
    "acrobot": {
        "clean_flip_fraction": 0.0902,
        "clean_q14_fire_fraction": 0.0,
        "clean_qmax_quantiles": [-70.6982, -68.5829, -65.8428, -62.5999, -46.5047],
        "clean_st_fire_fraction": 0.2378,
        "clean_steps": 2527,
        "epsilon": 0.2,
        "flip_loss_mean": 0.084236,
        "qvalue_threshold": -65.8428,
        "st_threshold": 0.16285,
        "state_mean": [0.530115, 0.000517, 0.21758, 0.018638, 0.06053, -0.139492],
        "state_std": [0.522486, 0.667822, 0.688988, 0.691091, 2.306566, 3.541241],
        "victim_sha256": "804f68a1e402436a",
    },
    "cartpole": {
        "clean_flip_fraction": 1.0,
        "clean_q14_fire_fraction": 1.0,
        "clean_qmax_quantiles": [11.6243, 41.0945, 41.2513, 41.4051, 41.9524],
        "clean_st_fire_fraction": 0.0199,
        "clean_steps": 8090,
        "epsilon": 0.2,
        "flip_loss_mean": 0.0656,
        "qvalue_threshold": 41.2513,
        "st_threshold": 0.00554,
        "state_mean": [-0.156912, -0.130538, -0.016289, -0.026318],
        "state_std": [0.219914, 0.223901, 0.035318, 0.21517],
        "victim_sha256": "db3bf29db4e931a8",
    },
    "grid": {
        "clean_flip_fraction": 1.0,
        "clean_q14_fire_fraction": 1.0,
        "clean_qmax_quantiles": [9.0171, 9.1905, 9.4206, 9.703, 10.0],
        "clean_st_fire_fraction": 0.0,
        "clean_steps": 390,
        "flip_loss_mean": 0.026514,
        "qvalue_threshold": 9.4206,
        "st_threshold": 0.04022,
        "state_mean": [4.230769, 6.769231],
        "state_std": [2.258449, 1.526879],
        "victim_sha256": "add14a0f7500cd3d",
    },
    "mountaincar": {
        "clean_flip_fraction": 0.5344,
        "clean_q14_fire_fraction": 0.0,
        "clean_qmax_quantiles": [-16.6218, -15.1422, -14.1299, -12.3765, -8.2827],
        "clean_st_fire_fraction": 0.2472,
        "clean_steps": 3443,
        "epsilon": 0.2,
        "flip_loss_mean": 0.310359,
        "qvalue_threshold": -14.1299,
        "st_threshold": 0.17032,
        "state_mean": [-0.429886, 0.008659],
        "state_std": [0.433265, 0.030039],
        "victim_sha256": "566c0342d69600e0",
    },
}
