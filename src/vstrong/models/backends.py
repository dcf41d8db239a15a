"""Encoder backends: the frozen encoder run by torch, or compiled once by OpenVINO.

The encoder never trains, so it can be converted and compiled for the machine it runs on;
the trainable decoder and ``z`` stay torch modules (an online learner keeps swapping or
updating them while the encoder runs compiled).

``compile_encoder(encoder, (W, H), "openvino")`` converts the encoder with OpenVINO's
``convert_model`` (straight from the torch module), stores the result as OpenVINO IR
(``encoder.xml`` + ``encoder.bin``, float32 weights) in a content-keyed folder of the
compiled cache (:func:`compiled_cache_dir`), and compiles it for the CPU with
``PERFORMANCE_HINT=LATENCY`` and float32 inference precision (parity with torch). The key
(:func:`compiled_key`) names the encoder, a SHA-256 of its *weights' content* (the tensors
as loaded, so a test's random encoder or re-saved weights never reuse another's graph),
the input size, the number of feature levels and the OpenVINO version; the folder is
written to a temporary sibling and renamed into place, so a crash never leaves half a
graph and the second run reads it instead of converting again.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import shutil
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from vstrong.models.encoders import Encoder
from vstrong.utils.atomic import atomic_write_text, make_temp_dir, replace_dir
from vstrong.utils.errors import UserError
from vstrong.utils.optional import MissingDependencyError, package_version

BACKENDS: tuple[str, ...] = ("auto", "torch", "openvino")
"""Encoder backend names. ``auto`` (the default everywhere) resolves per model and device
(:func:`resolve_backend`): ``openvino`` for a V-STRONG model on the CPU when the package is
installed (2x faster encoder on this project's 2-core CPU, the same costs within 1e-5),
else ``torch``."""

ENV_BACKEND = "VSTRONG_ENCODER_BACKEND"
"""Environment variable that replaces what ``auto`` resolves to (``torch`` or
``openvino``): a deployment pins one backend without editing every command line."""

# Bump when the way the graph is converted or stored changes, so old folders are not read.
COMPILED_VERSION = 1

_XML = "encoder.xml"
_BIN = "encoder.bin"


class UnknownBackendError(UserError, ValueError):
    """A backend name that is not one of :data:`BACKENDS`."""


class BackendError(UserError):
    """A backend that cannot run this model or device."""


def check_backend(name: str) -> str:
    """``name`` if it is a known backend, else an :class:`UnknownBackendError`."""
    if name not in BACKENDS:
        raise UnknownBackendError(
            f"unknown backend {name!r}; known backends: {', '.join(BACKENDS)}"
        )
    return name


def resolve_backend(name: str, model: nn.Module | None = None, device: str = "cpu") -> str:
    """The backend that runs: ``name`` itself unless it is ``auto``.

    ``auto`` → the value of :data:`ENV_BACKEND` when set; else ``openvino`` when it is
    installed, the device is the CPU and the model is a V-STRONG model (the baselines use
    their encoder features in their own ways); else ``torch``.

    Raises:
        UnknownBackendError: an unknown ``name`` or :data:`ENV_BACKEND` value.
    """
    check_backend(name)
    if name != "auto":
        return name
    pinned = os.environ.get(ENV_BACKEND, "").strip()
    if pinned:
        if pinned not in BACKENDS or pinned == "auto":
            raise UnknownBackendError(
                f"{ENV_BACKEND}={pinned!r} is not a backend; use 'torch' or 'openvino'"
            )
        return pinned
    splittable = model is None or all(hasattr(model, a) for a in ("decode", "score_raw", "decoder"))
    if torch.device(device).type == "cpu" and splittable and package_version("openvino"):
        return "openvino"
    return "torch"


def _import_openvino() -> ModuleType:
    try:
        import openvino
    except ImportError as e:
        raise MissingDependencyError(
            f"backend 'openvino' needs the optional package 'openvino', which is not "
            f"installed ({e}). Install it with: pip install 'vstrong[openvino]'"
        ) from e
    return openvino


def available_backends() -> list[tuple[str, bool, str]]:
    """``(name, available, version or why not)`` for each backend, without importing it;
    the last row says what ``auto`` resolves to for a V-STRONG model on the CPU."""
    rows = [("torch", True, f"torch {torch.__version__}")]
    ov = package_version("openvino")
    rows.append(
        ("openvino", ov is not None, f"openvino {ov}" if ov else "pip install 'vstrong[openvino]'")
    )
    try:
        auto = f"-> {resolve_backend('auto')}"
        if os.environ.get(ENV_BACKEND, "").strip():
            auto += f" (pinned by {ENV_BACKEND})"
        rows.append(("auto", True, auto))
    except UnknownBackendError as e:
        rows.append(("auto", False, str(e)))
    return rows


def compiled_cache_dir() -> Path:
    """Default compiled-encoder cache: ``$XDG_CACHE_HOME/vstrong/compiled`` (default
    ``~/.cache/vstrong/compiled``)."""
    base = os.environ.get("XDG_CACHE_HOME")
    root = Path(base).expanduser() if base else Path.home() / ".cache"
    return root / "vstrong" / "compiled"


def encoder_digest(encoder: nn.Module) -> str:
    """SHA-256 (hex) of an encoder's class, name and the content of every tensor of its
    state dict (names, dtypes, shapes, values): the weights as they are in memory, so two
    encoders with equal digests compute the same features."""
    meta = getattr(encoder, "meta", None)
    h = hashlib.sha256(
        f"vstrong-compiled-{COMPILED_VERSION}\n{type(encoder).__qualname__}\n"
        f"{getattr(meta, 'name', '')}\n".encode()
    )
    for name, t in encoder.state_dict().items():
        t = t.detach().to("cpu").contiguous()
        h.update(f"{name} {t.dtype} {tuple(t.shape)}\n".encode())
        # bytes of the raw storage: bfloat16 has no numpy dtype, so view as uint8
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def compiled_key(
    encoder: Encoder,
    input_size: tuple[int, int],
    levels: int,
    backend_version: str,
    digest: str | None = None,
) -> str:
    """``<encoder>-<12 hex of the weights' content>-<W>x<H>-l<levels>-ov<version>``."""
    name = getattr(getattr(encoder, "meta", None), "name", type(encoder).__name__)
    digest = digest if digest is not None else encoder_digest(encoder)
    w, h = input_size
    version = "".join(c if c.isalnum() or c in ".-" else "_" for c in backend_version)
    return f"{name}-{digest[:12]}-{w}x{h}-l{levels}-ov{version}"


class _Levels(nn.Module):
    """The encoder with a fixed number of levels, returning a tuple (what tracing needs)."""

    def __init__(self, encoder: nn.Module, levels: int) -> None:
        super().__init__()
        self.encoder = encoder
        self.levels = levels

    def forward(self, x: Tensor) -> tuple[Tensor, ...]:
        return tuple(self.encoder(x, levels=self.levels))


class CompiledEncoder:
    """A frozen encoder behind a backend: ``(B, 3, H, W)`` normalised float32 image →
    the finest ``levels`` feature maps, as ``encoder(x, levels=levels)`` gives them.

    Attributes:
        backend: ``"torch"`` or ``"openvino"``.
        levels: number of feature maps returned (finest first).
        input_size: ``(W, H)`` the graph was compiled for (torch: any size).
        compile_seconds: time spent converting (first use) or loading (cache hit) and
            compiling; 0 for torch.
        from_cache: the converted graph was read from the cache (no conversion ran).
        path: the cache folder of the converted graph (None for torch, or when the cache
            could not be written).
    """

    def __init__(
        self,
        backend: str,
        run: Callable[[Tensor], list[Tensor]],
        levels: int,
        input_size: tuple[int, int],
        compile_seconds: float = 0.0,
        from_cache: bool = False,
        path: Path | None = None,
    ) -> None:
        self.backend = backend
        self._run = run
        self.levels = levels
        self.input_size = input_size
        self.compile_seconds = compile_seconds
        self.from_cache = from_cache
        self.path = path

    def __call__(self, x: Tensor) -> list[Tensor]:
        """``(B, 3, H, W)`` → one ``(B, C_i, ceil(H/s_i), ceil(W/s_i))`` float32 tensor per
        level."""
        return self._run(x)


def compile_encoder(
    encoder: Encoder,
    input_size: tuple[int, int],
    backend: str = "torch",
    levels: int | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    threads: int | None = None,
) -> CompiledEncoder:
    """The frozen ``encoder`` behind ``backend``.

    Args:
        encoder: the frozen encoder (not modified: OpenVINO converts a copy).
        input_size: model input ``(W, H)``; the OpenVINO graph is fixed to it (any batch).
        backend: ``"torch"``, ``"openvino"`` or ``"auto"`` (:func:`resolve_backend`).
        levels: number of feature maps (finest first; None: all of ``encoder.meta``).
        cache_dir: compiled cache root (default :func:`compiled_cache_dir`).
        threads: OpenVINO inference threads (default ``torch.get_num_threads()``, so both
            backends use the same cores).

    Raises:
        UnknownBackendError: ``backend`` is not known.
        MissingDependencyError: ``openvino`` is not installed (names the extra).
    """
    backend = resolve_backend(backend)
    n_levels = (
        len(encoder.meta.strides)
        if levels is None
        else max(1, min(int(levels), len(encoder.meta.strides)))
    )
    if backend == "torch":

        def run_torch(x: Tensor) -> list[Tensor]:
            with torch.no_grad():
                return encoder(x, levels=n_levels)

        return CompiledEncoder("torch", run_torch, n_levels, tuple(input_size))
    return _compile_openvino(encoder, tuple(input_size), n_levels, cache_dir, threads)


def _compile_openvino(
    encoder: Encoder,
    input_size: tuple[int, int],
    levels: int,
    cache_dir: str | os.PathLike[str] | None,
    threads: int | None,
) -> CompiledEncoder:
    ov = _import_openvino()
    t0 = time.perf_counter()
    root = Path(cache_dir).expanduser() if cache_dir is not None else compiled_cache_dir()
    key = compiled_key(encoder, input_size, levels, ov.__version__)
    folder = root / key
    core = ov.Core()
    model = None
    from_cache = False
    stale = False
    if _complete(folder):
        try:
            model = core.read_model(str(folder / _XML))
            from_cache = True
        except RuntimeError as e:
            stale = True  # damaged by hand: convert again and replace it
            warnings.warn(
                f"{folder}: unreadable compiled encoder ({e}); converting again", stacklevel=3
            )
    path: Path | None = folder
    if model is None:
        model = _convert(ov, encoder, input_size, levels)
        path = _store(ov, model, root, folder, key, encoder, input_size, levels, stale)
    config = {
        "PERFORMANCE_HINT": "LATENCY",
        "INFERENCE_NUM_THREADS": int(threads if threads is not None else torch.get_num_threads()),
        # float32 everywhere: CPUs with bf16 / AMX would otherwise default to bf16
        "INFERENCE_PRECISION_HINT": "f32",
    }
    compiled = core.compile_model(model, "CPU", config)
    seconds = time.perf_counter() - t0
    request = compiled.create_infer_request()
    w, h = input_size

    def run_openvino(x: Tensor) -> list[Tensor]:
        if x.ndim != 4 or tuple(x.shape[1:]) != (3, h, w):
            raise ValueError(
                f"openvino encoder compiled for (B, 3, {h}, {w}), got {tuple(x.shape)}"
            )
        device = x.device
        arr = np.ascontiguousarray(x.detach().to("cpu", torch.float32).numpy())
        request.infer({0: arr})
        # copies: the request's output buffers are reused by the next call
        out = [
            torch.from_numpy(np.array(request.get_output_tensor(i).data, copy=True))
            for i in range(levels)
        ]
        return [o.to(device) for o in out] if device.type != "cpu" else out

    return CompiledEncoder("openvino", run_openvino, levels, input_size, seconds, from_cache, path)


def _convert(ov: ModuleType, encoder: Encoder, input_size: tuple[int, int], levels: int) -> Any:
    """Trace a contiguous CPU copy of the encoder into an OpenVINO model (batch dynamic)."""
    w, h = input_size
    module = _Levels(copy.deepcopy(encoder), levels).eval()
    module = module.to("cpu", memory_format=torch.contiguous_format)
    with warnings.catch_warnings(), torch.no_grad():
        # tracing warns about Python ints computed from shapes (the SAME padding); the
        # spatial shape is fixed in the graph, so those constants are right
        warnings.simplefilter("ignore")
        return ov.convert_model(
            module, example_input=torch.zeros(1, 3, h, w), input=[(-1, 3, h, w)]
        )


def _store(
    ov: ModuleType,
    model: Any,
    root: Path,
    folder: Path,
    key: str,
    encoder: Encoder,
    input_size: tuple[int, int],
    levels: int,
    replace: bool = False,
) -> Path | None:
    """Write the IR to a temporary folder and rename it to ``folder``; None (and a
    warning) when the cache cannot be written, the graph is then used from memory."""
    try:
        root.mkdir(parents=True, exist_ok=True)
        tmp = make_temp_dir(root, f".{key}.tmp-")
    except OSError as e:
        warnings.warn(f"cannot write the compiled encoder cache in {root} ({e})", stacklevel=4)
        return None
    try:
        # float32 weights: save_model would halve them to float16 by default
        ov.save_model(model, str(tmp / _XML), compress_to_fp16=False)
        info = {
            "encoder": encoder.meta.name,
            "input_size": list(input_size),
            "levels": levels,
            "openvino": ov.__version__,
            "version": COMPILED_VERSION,
        }
        atomic_write_text(tmp / "info.json", json.dumps(info, indent=2) + "\n")
        if replace:  # an unreadable folder is replaced whole
            replace_dir(tmp, folder)
        else:
            try:
                os.rename(tmp, folder)
            except OSError:  # another process wrote it first (the same content), or junk
                if _complete(folder):
                    shutil.rmtree(tmp, ignore_errors=True)
                else:
                    replace_dir(tmp, folder)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        warnings.warn(f"cannot write the compiled encoder cache {folder} ({e})", stacklevel=4)
        return None
    return folder


def _complete(folder: Path) -> bool:
    return (folder / _XML).is_file() and (folder / _BIN).is_file()
