"""Opening ONNX models the way the pipeline runs them, detector and policy alike."""

from __future__ import annotations

from pathlib import Path

import onnxruntime as ort

from scopecli.core.errors import ScopeError


def execution_providers(requested: list[str] | None, model: Path) -> list[str]:
    """The requested onnxruntime providers, checked; by default CUDA where this onnxruntime
    build has it, then the CPU."""
    available = ort.get_available_providers()
    if not requested:
        return [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in available]
    unknown = [p for p in requested if p not in available]
    if unknown:
        raise ScopeError(f"{model}: execution provider {unknown[0]} not available (have {', '.join(available)})")
    return requested


def open_session(path: Path, providers: list[str] | None, threads: int, what: str = "detector") -> ort.InferenceSession:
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
