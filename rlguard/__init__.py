"""rlguard: online clustering-based detection of adversarial attacks on RL agents, over Zenoh.

The public API, imported lazily (the detector pulls in torch and numba; `import rlguard` stays
cheap):

    from rlguard import MonitoredEnv, Guard, Partition, fit_partition

Subpackages: `rlguard.protocol` (messages, codec, keys), `rlguard.monitor` (the online detector,
pure), `rlguard.simulators` (envs, victims, attacks), `rlguard.evaluation` (offline harness),
`rlguard.services` (the only zenoh code: nodes, client, CLI).
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

# In the source tree the subpackages are the design card's top-level folders beside this one
# (setuptools maps them for the wheel and the editable install); running from a checkout with
# only PYTHONPATH set finds them here.
_SOURCE_ROOT = Path(__file__).resolve().parent.parent
if not (Path(__file__).resolve().parent / "monitor").is_dir() and (
    _SOURCE_ROOT / "monitor" / "__init__.py"
).is_file():
    __path__.append(str(_SOURCE_ROOT))

_PUBLIC: dict[str, str] = {
    "MonitoredEnv": "rlguard.services.client",
    "MonitoredVectorEnv": "rlguard.services.client",
    "Guard": "rlguard.services.client",
    "AttackDetected": "rlguard.services.client",
    "GuardError": "rlguard.services.client",
    "check_partition_spaces": "rlguard.services.client",
    "Partition": "rlguard.monitor.partition",
    "fit_partition": "rlguard.monitor.partition",
    "FitConfig": "rlguard.monitor.fitting",
    "fit_monitor": "rlguard.monitor.fitting",
    "DetectorStream": "rlguard.monitor.detector",
}

__all__ = sorted(_PUBLIC)


def __getattr__(name: str) -> Any:
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'rlguard' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_PUBLIC])
