"""Files shipped inside the package: trained policies (``policies/<name>/``: config.json,
model.safetensors, tracking.json) and future-state predictors (``predictors/<name>/``: config.json,
model.safetensors, meta.json). Each came from a command recorded in the folder's ``README.md``."""

from __future__ import annotations

from pathlib import Path

POLICY_ROOT = Path(__file__).parent / "policies"
PREDICTOR_ROOT = Path(__file__).parent / "predictors"


def bundled_policies() -> list[str]:
    """Names of the policies shipped with this install (sorted)."""
    if not POLICY_ROOT.is_dir():
        return []
    return sorted(p.name for p in POLICY_ROOT.iterdir() if (p / "model.safetensors").is_file())


def bundled_policy(name: str) -> Path:
    """Folder of the bundled policy ``name``; a clear error listing the ones there are otherwise."""
    path = POLICY_ROOT / name
    if not (path / "model.safetensors").is_file():
        have = ", ".join(bundled_policies()) or "none"
        raise FileNotFoundError(f"bundled:{name}: no such bundled policy (have: {have})")
    return path


def bundled_predictors() -> list[str]:
    """Names of the predictors shipped with this install (sorted)."""
    if not PREDICTOR_ROOT.is_dir():
        return []
    return sorted(p.name for p in PREDICTOR_ROOT.iterdir() if (p / "model.safetensors").is_file())


def bundled_predictor(name: str) -> Path:
    """Folder of the bundled predictor ``name``; a clear error listing the ones there are otherwise."""
    path = PREDICTOR_ROOT / name
    if not (path / "model.safetensors").is_file():
        have = ", ".join(bundled_predictors()) or "none"
        raise FileNotFoundError(f"bundled:{name}: no such bundled predictor (have: {have})")
    return path
