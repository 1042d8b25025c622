"""Where the shipped configs live: inside the package for a wheel, at the repo top otherwise."""
from __future__ import annotations

from pathlib import Path

_PKG = Path(__file__).resolve().parents[1]


def _pick(inside: str, top: str) -> Path:
    p = _PKG / inside
    if p.is_dir():
        return p
    return _PKG.parent / top


def config_dir() -> str:
    """Absolute path of the Hydra config directory (``configs/``)."""
    return str(_pick("_configs", "configs"))


def sweeps_dir() -> str:
    """Absolute path of the ready studies (``sweeps/``)."""
    return str(_pick("_sweeps", "sweeps"))
