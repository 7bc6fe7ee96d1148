"""Where the models that ship with scope are: installed beside the code, or in a checkout."""

from __future__ import annotations

from pathlib import Path

from scopecli.core.errors import ScopeError

DETECTOR = "vehicles.onnx"  # the aerial-vehicle detector in weights_export/, installed as scopecli.weights
POLICY = "scopenet.onnx"  # the trained policy beside it, when one ships
SCOUT = "scout.json"  # the scout policy's network (`policies.scout`), when one ships
TRUNK = "vehicle-net.pt"  # the compact detector's weights: the frozen trunk of model D (the shipped policy's)


def shipped_model(name: str = DETECTOR, option: str = "--detector") -> Path:
    """A model shipped with scope: installed beside the code (scopecli/weights/), or in the
    weights_export/ folder of a source checkout."""
    here = Path(__file__).resolve().parents[1]  # the scopecli package
    for folder in (here / "weights", here.parent / "weights_export"):
        if (folder / name).is_file():
            return folder / name
    raise ScopeError(f"{name}: the shipped model is missing from this installation; reinstall scope or pass {option}")


def shipped_if_any(name: str) -> Path | None:
    """The shipped model of this name, or None where this installation has none."""
    try:
        return shipped_model(name)
    except ScopeError:
        return None
