"""Opening ONNX models the way the pipeline runs them, detector and policy alike."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import onnxruntime as ort

from scopecli.core.errors import ScopeError

Provider = str | tuple[str, dict[str, object]]  # a name, or a name and its options


@dataclass(frozen=True)
class Device:
    provider: str  # what onnxruntime calls it
    package: str  # the onnxruntime package that has it
    option: str | None = None  # the provider option the part after the colon sets (cuda:1)
    then: tuple[str, ...] = ("CPUExecutionProvider",)  # where operators it lacks run


# --device NAME[:N] -> an onnxruntime execution provider. Each needs its own onnxruntime package,
# installed in place of the CPU one (the packages all install the same `onnxruntime` module).
DEVICES: dict[str, Device] = {
    "cpu": Device("CPUExecutionProvider", "onnxruntime", then=()),
    "cuda": Device("CUDAExecutionProvider", "onnxruntime-gpu", "device_id"),
    "tensorrt": Device("TensorrtExecutionProvider", "onnxruntime-gpu (with TensorRT)", "device_id",
                       ("CUDAExecutionProvider", "CPUExecutionProvider")),
    "openvino": Device("OpenVINOExecutionProvider", "onnxruntime-openvino", "device_type"),
    "directml": Device("DmlExecutionProvider", "onnxruntime-directml", "device_id"),
    "coreml": Device("CoreMLExecutionProvider", "onnxruntime (macOS)"),
}


def device_providers(device: str) -> list[Provider]:
    """The providers of `--device NAME[:N]`, checked against this onnxruntime build."""
    name, _, index = device.lower().partition(":")
    if name not in DEVICES:
        raise ScopeError(f"--device {device}: unknown device; choose one of {', '.join(DEVICES)} (e.g. cuda:1)")
    d = DEVICES[name]
    available = ort.get_available_providers()
    if d.provider not in available:
        raise ScopeError(f"--device {device}: this onnxruntime has no {d.provider} (it has {', '.join(available)}); "
                         f"install {d.package} in place of onnxruntime")
    first: Provider = d.provider
    if index:
        if d.option is None:
            raise ScopeError(f"--device {device}: {name} takes no device number")
        if d.option == "device_id" and not index.isdigit():
            raise ScopeError(f"--device {device}: the device number must be 0, 1, ...")
        first = (d.provider, {d.option: int(index) if d.option == "device_id" else index.upper()})
    return [first, *(p for p in d.then if p in available)]


def execution_providers(requested: list[Provider] | None, model: Path) -> list[Provider]:
    """The requested onnxruntime providers, checked; by default CUDA where this onnxruntime
    build has it, then the CPU."""
    available = ort.get_available_providers()
    if not requested:
        return [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in available]
    unknown = [name for name in (p if isinstance(p, str) else p[0] for p in requested) if name not in available]
    if unknown:
        raise ScopeError(f"{model}: execution provider {unknown[0]} not available (have {', '.join(available)})")
    return requested


def open_session(path: Path, providers: list[Provider] | None, threads: int, what: str = "detector") -> ort.InferenceSession:
    """An onnxruntime session as the pipeline runs them (detector and policy alike): `threads`
    intra-op threads (0: onnxruntime's choice, one per core), operators run in sequence, and
    no spinning. Idle pool threads spinning after each call would steal the cores that
    decoding, tracking and encoding run on between calls: measured on 2 cores, the default
    1080p run went from 29 to 41 fps when the policy's session stopped spinning."""
    if not path.is_file():
        raise ScopeError(f"{path}: {what} model not found")
    options = ort.SessionOptions()
    if threads:
        options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    chosen = execution_providers(providers, path)
    try:
        return ort.InferenceSession(str(path), options, providers=chosen)
    except Exception as exc:  # onnxruntime raises several unrelated types for unreadable files
        raise ScopeError(f"{path}: not a loadable ONNX model ({str(exc).splitlines()[0][:200]})") from None
