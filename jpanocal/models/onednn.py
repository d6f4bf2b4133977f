"""oneDNN convolutions inside XLA:CPU programs: ``UNet(conv="onednn")``.

Why: on XLA:CPU (jax 0.10.2) the weight gradient of a 3×3 convolution at high resolution
runs at ~25 GFLOP/s; even after the (since removed) ``fastconv`` banded rewrite, the full-parameter Adam step
of the Pano3D UNet at 256×512, B=4, took 2.05× torch's (BENCHMARKS.md "UNet training on
CPU"). torch's CPU convolutions are oneDNN's. The remaining gap was in the convolutions
themselves (forward, input gradient and weight gradient), which no rewrite in terms of XLA
operations closed.

What: the three convolution operations (forward, input gradient, weight gradient) as XLA
FFI custom calls (``jax.ffi.ffi_call``) implemented with oneDNN, in
``_onednn_conv.cc``. :func:`conv2d` is a ``jax.custom_vjp`` over them with the signature and
values of ``lax.conv_general_dilated`` with SAME/VALID padding (stride 1, NHWC input, HWIO kernel, zero padding, float32),
and :class:`OneDNNConv` is the ``nn.Conv`` drop-in (same parameters, so checkpoints and the
torch bridge are unaffected). :func:`max_pool3` is the dense 3×3 max-pool of the UNet's
antialiased downsampling in oneDNN, with a ``custom_vjp`` that reads the winning window cell
from oneDNN's workspace (XLA's version recomputes nine comparison masks in the backward).
Everything else in the network (BN, ReLU, blur, upsampling, concatenation) stays XLA.

How it is built: not at install time. The first use compiles ``_onednn_conv.cc`` (~5 s)
with the system C++ compiler (``$CXX``, else ``c++``/``g++``) against jaxlib's FFI headers
(``jax.ffi.include_dir()``) and oneDNN, and caches the shared library under
``$JPANOCAL_CACHE_DIR`` (default ``~/.cache/jpanocal``), keyed by a hash of the source, the
compiler command and the jaxlib and oneDNN versions. oneDNN comes with the package on x86-64 Linux (core dependencies since
issue 19; the ``onednn`` extra is kept, empty, for old install lines: Intel's ``onednn-cpu-gomp`` and
``onednn-devel-cpu-gomp`` wheels, oneDNN 3.2, Apache-2.0, ~40 MB download) or from
``$JPANOCAL_ONEDNN_ROOT`` (a prefix with ``include/oneapi/dnnl/dnnl.hpp`` and
``lib/libdnnl.so*``; Debian's ``libdnnl-dev`` under ``/usr`` is also found). When any piece
is missing, :func:`available` is False, :func:`status` says which, and using
``conv="onednn"`` raises :class:`OneDNNUnavailable` with that reason. Nothing is compiled
or loaded at import. Since issue 19 the wheels are core dependencies on x86-64 Linux, and
``conv="auto"`` (the default of ``create_model`` and ``jpanocal calibrate``) picks
``"onednn"`` wherever :func:`available` is True (``unet.resolve_conv``).

Semantics: forward values equal XLA's convolution up to float32 summation order (oneDNN
and XLA accumulate in different orders; ``tests/test_onednn.py`` checks forward, input and
weight gradients against a float64 NumPy oracle and ``UNet(conv="onednn")`` against
``conv="default"``). CPU only: a custom call has no GPU lowering, so on a GPU use
``conv="default"``. Under ``jax.vmap`` the custom calls run once per mapped element
(``vmap_method="sequential"``); :class:`OneDNNConv` folds leading batch dimensions into the
convolution's batch itself, as ``nn.Conv`` does.

Threads: oneDNN runs an OpenMP team of ``omp_get_max_threads()`` threads (all cores; set
``OMP_NUM_THREADS`` to change it). XLA may run two independent custom calls on two of its
threads at once (a layer's input and weight gradients are independent); by default the
extension serialises them with one lock, so that two OpenMP teams never share the cores.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
from jax import lax
from jaxtyping import Array, Float

from jpanocal._openmp import passive_wait
from jpanocal.models.convbase import Conv2D, Pads, normalise_padding

__all__ = [
    "OneDNNConv",
    "OneDNNUnavailable",
    "available",
    "conv2d",
    "max_pool3",
    "status",
    "version",
]

SOURCE = Path(__file__).with_name("_onednn_conv.cc")
_TARGETS = {
    "fwd": "jpanocal_onednn_conv_fwd",
    "bwd_data": "jpanocal_onednn_conv_bwd_data",
    "bwd_weights": "jpanocal_onednn_conv_bwd_weights",
    "pool_fwd": "jpanocal_onednn_max_pool3_fwd",
    "pool_bwd": "jpanocal_onednn_max_pool3_bwd",
}
_SYMBOLS = {
    "fwd": "JpanocalConvFwd",
    "bwd_data": "JpanocalConvBwdData",
    "bwd_weights": "JpanocalConvBwdWeights",
    "pool_fwd": "JpanocalPoolFwd",
    "pool_bwd": "JpanocalPoolBwd",
}
_INSTALL_HINT = (
    "reinstall jpanocal on x86-64 Linux (pip install -e ., which brings Intel's oneDNN "
    'wheels; the "jpanocal[onednn]" extra is kept for old install lines) or set '
    "$JPANOCAL_ONEDNN_ROOT"
)


class OneDNNUnavailable(RuntimeError):
    """The oneDNN convolution extension cannot be built or loaded here (the message says why)."""


class _DnnlVersion(ctypes.Structure):
    _fields_ = [
        ("major", ctypes.c_int),
        ("minor", ctypes.c_int),
        ("patch", ctypes.c_int),
        ("hash", ctypes.c_char_p),
        ("cpu_runtime", ctypes.c_uint),
        ("gpu_runtime", ctypes.c_uint),
    ]


def _roots() -> list[Path]:
    env = os.environ.get("JPANOCAL_ONEDNN_ROOT")
    if env:
        return [Path(env)]
    return [Path(sys.prefix), Path(sys.base_prefix), Path("/usr/local"), Path("/usr")]


def _find_onednn() -> tuple[Path, Path]:
    """``(include_dir, libdnnl)`` from the first root that has both, else OneDNNUnavailable."""
    tried = []
    for root in dict.fromkeys(_roots()):
        inc = root / "include"
        libs = [root / "lib", root / "lib64", root / "lib" / "x86_64-linux-gnu"]
        lib = next(
            (d / n for d in libs for n in ("libdnnl.so.3", "libdnnl.so") if (d / n).is_file()), None
        )
        if (inc / "oneapi" / "dnnl" / "dnnl.hpp").is_file() and lib is not None:
            return inc, lib
        tried.append(str(root))
    raise OneDNNUnavailable(
        f"oneDNN headers (include/oneapi/dnnl/dnnl.hpp) and library (lib/libdnnl.so*) not "
        f"found under {', '.join(tried)}: {_INSTALL_HINT}"
    )


def _compiler() -> str:
    for cand in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if cand and shutil.which(cand):
            return shutil.which(cand)  # type: ignore[return-value]
    raise OneDNNUnavailable(
        "no C++ compiler found ($CXX, c++, g++, clang++) to build the extension"
    )


def _cache_dir() -> Path:
    return Path(os.environ.get("JPANOCAL_CACHE_DIR", Path.home() / ".cache" / "jpanocal"))


def _dnnl_version(lib: Path) -> str:
    # The first load of libdnnl also loads (and initialises) the system libgomp: with a
    # passive wait policy unless the user chose one (jpanocal._openmp).
    with passive_wait():
        handle = ctypes.CDLL(str(lib))
    handle.dnnl_version.restype = ctypes.POINTER(_DnnlVersion)
    v = handle.dnnl_version().contents
    return f"{v.major}.{v.minor}.{v.patch}"


def _build(inc: Path, lib: Path, dnnl_version: str) -> Path:
    cxx = _compiler()
    flags = ["-O2", "-std=c++17", "-shared", "-fPIC"]
    cmd_tail = [f"-I{jax.ffi.include_dir()}", f"-I{inc}", str(lib), f"-Wl,-rpath,{lib.parent}"]
    import jaxlib

    key = hashlib.sha256()
    for part in (
        SOURCE.read_bytes(),
        " ".join([cxx, *flags, *cmd_tail]).encode(),
        jaxlib.__version__.encode(),
        dnnl_version.encode(),
    ):
        key.update(part)
    out_dir = _cache_dir() / "onednn"
    out = out_dir / f"jpanocal_onednn_{key.hexdigest()[:16]}.so"
    if out.is_file():
        return out
    out_dir.mkdir(parents=True, exist_ok=True)
    # Compile to a temporary name and rename: concurrent first uses (pytest -n, two notebooks)
    # never load a half-written library.
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out_dir)
    os.close(fd)
    cmd = [cxx, *flags, str(SOURCE), *cmd_tail, "-o", tmp]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if res.returncode != 0:
            raise OneDNNUnavailable(
                f"building the oneDNN extension failed ({' '.join(cmd)}):\n{res.stderr[-4000:]}"
            )
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out


class _Loaded(NamedTuple):
    ext: ctypes.CDLL
    version: str  # "oneDNN 3.2.0"
    lib: Path  # libdnnl
    so: Path  # the built extension


@functools.cache
def _library() -> _Loaded:
    """Build (once per source/version), load and register the extension; cached per process."""
    inc, lib = _find_onednn()
    dnnl_version = _dnnl_version(lib)
    so = _build(inc, lib, dnnl_version)
    try:
        with passive_wait():  # in case libdnnl/libgomp were not loaded yet (_dnnl_version)
            ext = ctypes.CDLL(str(so))
    except OSError as err:
        raise OneDNNUnavailable(f"loading the oneDNN extension {so} failed: {err}") from err
    ext.JpanocalPoolWorkspaceBytes.restype = ctypes.c_int64
    ext.JpanocalPoolWorkspaceBytes.argtypes = [ctypes.c_int64] * 4
    for op, target in _TARGETS.items():
        jax.ffi.register_ffi_target(
            target, jax.ffi.pycapsule(getattr(ext, _SYMBOLS[op])), platform="cpu"
        )
    return _Loaded(ext, f"oneDNN {dnnl_version}", lib, so)


def available() -> bool:
    """Whether ``conv="onednn"`` can run here (builds the extension on first call)."""
    try:
        _library()
    except OneDNNUnavailable:
        return False
    return True


def status() -> str:
    """One line: the oneDNN library and extension in use, or why they are unavailable."""
    try:
        loaded = _library()
    except OneDNNUnavailable as err:
        return f"unavailable: {err}"
    return f"{loaded.version} ({loaded.lib}), extension {loaded.so}"


def version() -> str | None:
    """``"oneDNN 3.2.0"`` once the extension is loaded in this process (a ``conv="onednn"``
    model ran, or :func:`available` was called), else None. Never builds anything: it
    reports the oneDNN that ran (``summary.json``, benchmarks)."""
    if _library.cache_info().currsize == 0:
        return None
    return _library().version


def set_serial(on: bool) -> None:
    """Serialise oneDNN executions across XLA threads (default True; see module docstring)."""
    _library().ext.JpanocalSetSerial(ctypes.c_int(int(bool(on))))


def _check_cpu() -> None:
    if jax.default_backend() != "cpu":
        raise ValueError(
            f"the oneDNN kernels run on CPU only, and JAX's default backend is "
            f"{jax.default_backend()!r}: use conv='default' there"
        )


def _attrs(pads: Pads) -> dict[str, Any]:
    (pt, pb), (pl, pr) = pads
    return {"pt": np.int64(pt), "pb": np.int64(pb), "pl": np.int64(pl), "pr": np.int64(pr)}


def _call(op: str, shape: tuple[int, ...], a: Array, b: Array, pads: Pads) -> Array:
    _library()
    out = jax.ShapeDtypeStruct(shape, a.dtype)
    return jax.ffi.ffi_call(_TARGETS[op], out, vmap_method="sequential")(a, b, **_attrs(pads))


def _out_hw(x_shape, k_shape, pads: Pads) -> tuple[int, int]:
    (pt, pb), (pl, pr) = pads
    return x_shape[1] + pt + pb - k_shape[0] + 1, x_shape[2] + pl + pr - k_shape[1] + 1


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _conv2d(x: Array, kernel: Array, pads: Pads) -> Array:
    ho, wo = _out_hw(x.shape, kernel.shape, pads)
    return _call("fwd", (x.shape[0], ho, wo, kernel.shape[3]), x, kernel, pads)


def _conv2d_fwd(x, kernel, pads):
    return _conv2d(x, kernel, pads), (x, kernel)


def _conv2d_bwd(pads, res, g):
    x, kernel = res
    dx = _call("bwd_data", x.shape, g, kernel, pads)
    dw = _call("bwd_weights", kernel.shape, x, g, pads)
    return dx, dw


_conv2d.defvjp(_conv2d_fwd, _conv2d_bwd)


def conv2d(
    x: Float[Array, "n h w ci"],
    kernel: Float[Array, "kh kw ci co"],
    *,
    padding: Any = "SAME",
) -> Float[Array, "n ho wo co"]:
    """Stride-1 convolution (NHWC input, HWIO kernel, zero padding) run by oneDNN.

    Same values as XLA's convolution, ``lax.conv_general_dilated`` (up to float32
    summation order); float32 only. Raises :class:`OneDNNUnavailable` when the extension
    cannot be built here, and ``ValueError`` for other ranks, dtypes or a padding that leaves
    no output.
    """
    if x.ndim != 4:
        raise ValueError(f"expected x of shape (n, h, w, ci), got {tuple(x.shape)}")
    if kernel.ndim != 4 or kernel.shape[2] != x.shape[-1]:
        raise ValueError(
            f"expected kernel of shape (kh, kw, {x.shape[-1]}, co), got {tuple(kernel.shape)}"
        )
    if x.dtype != np.float32 or kernel.dtype != np.float32:
        raise ValueError(
            f"the oneDNN convolution is float32 only, got x {x.dtype} and kernel {kernel.dtype}; "
            "use conv='default' for other dtypes"
        )
    _check_cpu()
    pads = normalise_padding(padding, tuple(kernel.shape[:2]))
    ho, wo = _out_hw(x.shape, kernel.shape, pads)
    if ho < 1 or wo < 1:
        raise ValueError(
            f"padding {padding!r} leaves no output for input {tuple(x.shape)} and "
            f"kernel {tuple(kernel.shape[:2])}"
        )
    if x.shape[0] == 0:
        return lax.conv_general_dilated(
            x, kernel, (1, 1), pads, dimension_numbers=("NHWC", "HWIO", "NHWC")
        )
    return _conv2d(x, kernel, pads)


def _pool_workspace_bytes(shape: tuple[int, ...]) -> int:
    n = int(_library().ext.JpanocalPoolWorkspaceBytes(*(int(d) for d in shape)))
    if n < 0:
        raise ValueError(f"oneDNN has no max-pool for input shape {shape}")
    return n


@jax.custom_vjp
def _max_pool3(x: Array) -> Array:
    return _max_pool3_fwd(x)[0]


def _max_pool3_fwd(x):
    ws = jax.ShapeDtypeStruct((_pool_workspace_bytes(x.shape),), np.uint8)
    y, ws = jax.ffi.ffi_call(
        _TARGETS["pool_fwd"],
        (jax.ShapeDtypeStruct(x.shape, x.dtype), ws),
        vmap_method="sequential",
    )(x)
    return y, ws


def _max_pool3_bwd(ws, g):
    out = jax.ShapeDtypeStruct(g.shape, g.dtype)
    return (jax.ffi.ffi_call(_TARGETS["pool_bwd"], out, vmap_method="sequential")(g, ws),)


_max_pool3.defvjp(_max_pool3_fwd, _max_pool3_bwd)


def max_pool3(x: Float[Array, "n h w c"]) -> Float[Array, "n h w c"]:
    """Dense 3×3 max-pool, stride 1, padding 1 (torch ``MaxPool2d(3, 1, 1)``), in oneDNN.

    The values of ``jpanocal.models.unet._max_pool3``; the gradient goes to the first
    maximum of each window in row-major order (the tie rule of torch and XLA), read from
    the workspace that the forward wrote. Reverse mode only (a ``custom_vjp``); float32,
    CPU. ``UNet(conv="onednn")`` uses it in its antialiased max-pool.
    """
    if x.ndim != 4:
        raise ValueError(f"expected x of shape (n, h, w, c), got {tuple(x.shape)}")
    if x.dtype != np.float32:
        raise ValueError(f"the oneDNN max-pool is float32 only, got {x.dtype}")
    _check_cpu()
    return _max_pool3(x)


class OneDNNConv(Conv2D):
    """``nn.Conv`` (stride 1, no dilation, no groups) whose convolutions run in oneDNN.

    Same parameters, initialisers and call as ``nn.Conv`` (:class:`convbase.Conv2D`).
    """

    def _conv2d(self, x, kernel, padding):
        return conv2d(x, kernel, padding=padding)
