"""The corrector's settings from a config file's tables: ``[safety]`` (SafetyLimits; lengths in mm where
the key ends in _mm), ``[corrector]`` (CorrectorConfig's scalar settings), ``[breakthrough]``, and the tracker
calibration (X_MT, X_DI) from a calibration JSON. docs/CONFIG.md lists every key."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ronaf.compensation.online.breakthrough import BreakthroughConfig
from ronaf.compensation.online.safety import SafetyLimits
from ronaf.compensation.online.settings import CorrectorConfig
from ronaf.models.errors import FileFormatError, RonafValueError, checked_value, is_scalar
from ronaf.models.units import MM

MM_KEYS = {"max_correction_mm": "max_correction", "envelope_margin_mm": "envelope_margin",
           "retract_distance_mm": "retract_distance", "drb_translation_mm": "drb_translation",
           "unloaded_margin_mm": "unloaded_margin"}
BREAKTHROUGH_MM_KEYS = {"exclude_radius_mm": "exclude_radius", "clearance_mm": "clearance",
                        "lift_speed_mm_s": "lift_speed", "min_depth_mm": "min_depth"}
MS_KEYS = {"operator_timeout_ms": "operator_timeout"}  # milliseconds; 0 turns the check off (None)


def safety_table(limits: SafetyLimits) -> dict:
    """The [safety] table (its keys and units, as a config writes them) of the limits in force."""
    mm = {v: k for k, v in MM_KEYS.items()}
    ms = {v: k for k, v in MS_KEYS.items()}
    out = {}
    for name in limits.__dataclass_fields__:
        v = getattr(limits, name)
        if name in mm:
            out[mm[name]] = None if v is None else round(v * 1e3, 9)
        elif name in ms:
            out[ms[name]] = 0 if v is None else round(v * 1e3, 6)
        else:
            out[name] = float(v) if isinstance(v, (float, np.floating)) else v
    return out


def table_kwargs(table: dict, cls, mm_keys: dict[str, str], section: str, ms_keys: dict[str, str] | None = None) -> dict:
    """The keyword arguments of the dataclass ``cls`` a config table gives: a key in ``mm_keys`` is
    in millimetres and sets its field in m, one in ``ms_keys`` in milliseconds (0: None, off), the
    others are the fields themselves, each of its field's type; anything else is refused naming the
    known keys."""
    ms_keys = ms_keys or {}
    types = {k: f.type for k, f in cls.__dataclass_fields__.items()}
    fields = set(types) - set(mm_keys.values()) - set(ms_keys.values())
    kw = {}
    for k, v in dict(table).items():
        if k in mm_keys:
            kw[mm_keys[k]] = checked_value(section, k, v, "float") * MM
        elif k in ms_keys:
            ms = checked_value(section, k, v, "float")
            if ms < 0:
                raise RonafValueError(f"[{section}] {k} = {v!r}: >= 0 expected (0: off)")
            kw[ms_keys[k]] = ms * 1e-3 if ms > 0 else None
        elif k in fields:
            kw[k] = checked_value(section, k, v, types[k]) if is_scalar(types[k]) else v
        else:
            known = ", ".join(sorted(fields | set(mm_keys) | set(ms_keys)))
            raise RonafValueError(f"[{section}]: unknown key {k!r} (known: {known})")
    return kw


def breakthrough_config(table: dict) -> BreakthroughConfig:
    """BreakthroughConfig from a config's [breakthrough] table (lengths in mm where the key says)."""
    return BreakthroughConfig(**table_kwargs(table, BreakthroughConfig, BREAKTHROUGH_MM_KEYS, "breakthrough"))


def read_calibration(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(X_MT, X_DI) from a calibration JSON: the tool marker -> burr centre and the patient DRB ->
    implant frame, 4x4 in m."""
    path = Path(path)
    try:
        c = json.loads(path.read_text())
        X_MT, X_DI = np.asarray(c["X_MT"], float), np.asarray(c["X_DI"], float)
    except FileNotFoundError:
        raise FileFormatError(f"calibration file not found: {path}") from None
    except json.JSONDecodeError as e:
        raise FileFormatError(f"{path}: not valid JSON ({e})") from None
    except KeyError as e:
        raise FileFormatError(f"{path}: field {e} is missing (a calibration needs X_MT and X_DI)") from None
    except (TypeError, ValueError) as e:
        raise FileFormatError(f"{path}: {e}") from None
    for name, X in (("X_MT", X_MT), ("X_DI", X_DI)):
        if X.shape != (4, 4) or not np.all(np.isfinite(X)):
            raise FileFormatError(f"{path}: {name} must be a finite 4x4 pose")
    return X_MT, X_DI


def corrector_config(cfg: dict, calibration: str | Path | None = None) -> CorrectorConfig:
    """CorrectorConfig from the config's [safety] and [corrector] tables and, when given, the tracker
    calibration file (which switches the tracker correction on)."""
    kw = table_kwargs(cfg.get("safety", {}), SafetyLimits, MM_KEYS, "safety", MS_KEYS)
    X_MT, X_DI = read_calibration(calibration) if calibration else (None, None)
    # [corrector]: the scalar settings of CorrectorConfig (force_correction, feed_override, force_target, ...)
    scalar = {k for k, f in CorrectorConfig.__dataclass_fields__.items()
              if k not in ("limits", "X_MT", "X_DI", "model", "breakthrough")}
    cor = dict(cfg.get("corrector", {}))
    unknown = set(cor) - scalar
    if unknown:
        raise RonafValueError(f"[corrector]: unknown keys {sorted(unknown)} (known: {sorted(scalar)})")
    fields = CorrectorConfig.__dataclass_fields__
    cor = {k: checked_value("corrector", k, v, fields[k].type) for k, v in cor.items()}
    return CorrectorConfig(limits=SafetyLimits(**kw), X_MT=X_MT, X_DI=X_DI,
                           breakthrough=breakthrough_config(cfg.get("breakthrough", {})), **cor)
