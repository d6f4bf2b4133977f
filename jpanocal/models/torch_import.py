"""Strict conversion between PyTorch Pano3D UNet checkpoints and Flax variables.

Needs the ``torch`` extra (``pip install jpanocal[torch]``); torch is imported at
call time, so ``import jpanocal.models.torch_import`` works without it.

Key layout (DESIGN.md §4), for ``f`` in the preset's features and ``i`` in {0, 1}:

==========================================================  ==================================
torch state-dict key                                        Flax variable
==========================================================  ==================================
``enc.enc_block{f}.enc{f}_{i}.conv.{weight,bias}``          ``params/enc{f}_{i}/conv/{kernel,bias}``
``enc.enc_block{f}.enc{f}_{i}.activation.bn.{weight,bias}`` ``params/enc{f}_{i}/bn/{scale,bias}``
``….activation.bn.{running_mean,running_var}``              ``batch_stats/…/bn/{mean,var}``
``….activation.bn.num_batches_tracked``                     (optional, ignored; older torch lacks it)
``down.down{f}.filter``                                     (fixed blur; checked, not stored)
``bottleneck.bottleneck{i}.*``                              ``bottleneck{i}/*``
``up.up{f}.1.weight``                                       ``params/up{f}/kernel``
``dec.dec_block{f}.dec{f}_{i}.*``                           ``dec{f}_{i}/*``
``pred.conv.{weight,bias}``                                 ``params/pred/{kernel,bias}``
==========================================================  ==================================

Conv weights are ``(O, I, kh, kw)`` in torch and ``(kh, kw, I, O)`` (HWIO) in Flax;
both are cross-correlations, so the conversion is a transpose, never a flip.

Reading a checkpoint never runs code from the file (issue 18):

* plain state dicts (and dicts holding one) are read with ``torch.load(weights_only=True)``,
  torch's own restricted unpickler;
* whole pickled modules (the calibration repo's ``unet_release.pth``) are read with a
  restricted unpickler that never imports the original source tree, for *every* pickle
  in the file: torch's legacy (non-zip) format reads its magic number, protocol and
  system-info pickles through ``pickle_module.load`` before the main one, and those go
  through the same allow-list. It trusts only torch's tensor and parameter rebuild
  functions, ``torch.Size``, dtypes, layouts, ``torch.device``,
  ``collections.OrderedDict``, ``set``, ``frozenset`` and ``torch.nn.Parameter``.
  A global from a module that no model class lives in (``builtins``, ``os``,
  ``subprocess``, ``sys``, ``importlib``, ``pickle``, ...; :data:`_REFUSED_MODULES`) stops
  the load with an error naming it. Every other global (the checkpoint's own classes)
  becomes an inert stand-in that only records its arguments and state. Tensors are then
  gathered from the stand-ins' ``_parameters`` / ``_buffers`` / ``_modules`` the way
  ``nn.Module.state_dict()`` names them;
* TorchScript archives are refused: ``torch.load`` would hand them to ``torch.jit.load``,
  which runs the archive's own code (``__setstate__``) while loading.
"""

from __future__ import annotations

import collections
import os
import pickle
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np

from jpanocal.models.unet import PRESETS, UNet, create_model

_INSTALL_HINT = "loading or exporting torch weights needs torch: pip install jpanocal[torch]"
_BLUR = np.outer([1.0, 2.0, 1.0], [1.0, 2.0, 1.0]) / 16.0


def _torch():
    try:
        import torch
    except ImportError as err:
        raise ImportError(_INSTALL_HINT) from err
    return torch


def _as_model(preset: str | UNet) -> UNet:
    return preset if isinstance(preset, UNet) else create_model(preset)


def _blocks(model: UNet) -> list[tuple[str, str]]:
    """``(flax name, torch prefix)`` of every conv3×3 → ReLU → BN block."""
    out = []
    for f in model.features:
        out += [(f"enc{f}_{i}", f"enc.enc_block{f}.enc{f}_{i}") for i in range(2)]
    out += [(f"bottleneck{i}", f"bottleneck.bottleneck{i}") for i in range(2)]
    for f in reversed(model.features):
        out += [(f"dec{f}_{i}", f"dec.dec_block{f}.dec{f}_{i}") for i in range(2)]
    return out


def expected_state_dict_shapes(preset: str | UNet) -> dict[str, tuple[int, ...]]:
    """Every tensor key of the Pano3D state dict with its shape (``num_batches_tracked`` omitted)."""
    model = _as_model(preset)
    shapes: dict[str, tuple[int, ...]] = {}
    cin = 3
    ins = {}
    for f in model.features:
        ins[f"enc{f}_0"], ins[f"enc{f}_1"] = cin, f
        cin = f
    ins["bottleneck0"], ins["bottleneck1"] = model.features[-1], model.bottleneck
    for f in model.features:
        ins[f"dec{f}_0"], ins[f"dec{f}_1"] = 2 * f, f
    outs = {name: int(name.split("_")[0][3:]) for name in ins if not name.startswith("bott")}
    outs["bottleneck0"] = outs["bottleneck1"] = model.bottleneck
    for name, prefix in _blocks(model):
        c_in, c_out = ins[name], outs[name]
        shapes[f"{prefix}.conv.weight"] = (c_out, c_in, 3, 3)
        shapes[f"{prefix}.conv.bias"] = (c_out,)
        for leaf in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{prefix}.activation.bn.{leaf}"] = (c_out,)
    for f in model.features:
        shapes[f"down.down{f}.filter"] = (f, 1, 3, 3)
        cin = model.bottleneck if f == model.features[-1] else 2 * f
        shapes[f"up.up{f}.1.weight"] = (f, cin, 1, 1)
    shapes["pred.conv.weight"] = (1, model.features[0], 1, 1)
    shapes["pred.conv.bias"] = (1,)
    return shapes


class StateDictMismatchError(ValueError):
    """A state dict that does not fit the UNet. Its message is a report: a first line,
    then one indented line per kind of problem listing every key concerned (the CLI
    prints all of it)."""


def state_dict_to_variables(
    state_dict: Mapping[str, Any], *, preset: str | UNet = "pano3d", strict: bool = True
) -> dict[str, Any]:
    """Map a Pano3D state dict (tensors or arrays) to Flax ``{"params", "batch_stats"}``.

    Strict mode fails with one :class:`StateDictMismatchError` (a ``ValueError``) that
    lists every missing, unexpected, mis-shaped and non-finite (NaN or Inf) tensor by
    name, and any ``down.down{f}.filter`` that is not the fixed [1,2,1]² blur. With
    ``strict=False`` unexpected keys are ignored, but a missing, mis-shaped or
    non-finite tensor still fails (there is nothing to fill it with).
    """
    model = _as_model(preset)
    arrays = {str(k): _to_numpy(v) for k, v in state_dict.items()}
    # A leading "module." (DataParallel) is a wrapper artefact, not a layout change.
    if arrays and all(k.startswith("module.") for k in arrays):
        arrays = {k[len("module.") :]: v for k, v in arrays.items()}
    expected = expected_state_dict_shapes(model)
    missing = sorted(k for k in expected if k not in arrays)
    optional = {k for k in arrays if k.endswith(".activation.bn.num_batches_tracked")}
    optional &= {f"{p}.activation.bn.num_batches_tracked" for _, p in _blocks(model)}
    unexpected = sorted(k for k in arrays if k not in expected and k not in optional)
    misshaped = sorted(
        f"{k}: expected {expected[k]}, got {tuple(arrays[k].shape)}"
        for k in expected
        if k in arrays and tuple(arrays[k].shape) != expected[k]
    )
    bad_filter = sorted(
        k
        for k in expected
        if k.startswith("down.")
        and k in arrays
        and tuple(arrays[k].shape) == expected[k]
        and not np.allclose(arrays[k], _BLUR[None, None], atol=1e-6)
    )
    non_finite = sorted(
        k
        for k in expected
        if k in arrays
        and np.issubdtype(arrays[k].dtype, np.floating)
        and not np.all(np.isfinite(arrays[k]))
    )
    problems = []
    if non_finite:
        problems.append(f"non-finite (NaN or Inf) ({len(non_finite)}): " + ", ".join(non_finite))
    if missing:
        problems.append(f"missing ({len(missing)}): " + ", ".join(missing))
    if misshaped:
        problems.append(f"mis-shaped ({len(misshaped)}): " + "; ".join(misshaped))
    if strict and unexpected:
        problems.append(f"unexpected ({len(unexpected)}): " + ", ".join(unexpected))
    if strict and bad_filter:
        problems.append("not the fixed [1,2,1]x[1,2,1]/16 blur: " + ", ".join(bad_filter))
    if problems:
        raise StateDictMismatchError(
            f"state dict does not match the Pano3D UNet (features={tuple(model.features)}, "
            f"bottleneck={model.bottleneck}):\n  " + "\n  ".join(problems)
        )

    def conv(key):
        return np.ascontiguousarray(arrays[key].transpose(2, 3, 1, 0), dtype=np.float32)

    def vec(key):
        return np.asarray(arrays[key], dtype=np.float32)

    params: dict[str, Any] = {}
    stats: dict[str, Any] = {}
    for name, prefix in _blocks(model):
        bn = f"{prefix}.activation.bn"
        params[name] = {
            "conv": {"kernel": conv(f"{prefix}.conv.weight"), "bias": vec(f"{prefix}.conv.bias")},
            "bn": {"scale": vec(f"{bn}.weight"), "bias": vec(f"{bn}.bias")},
        }
        stats[name] = {"bn": {"mean": vec(f"{bn}.running_mean"), "var": vec(f"{bn}.running_var")}}
    for f in model.features:
        params[f"up{f}"] = {"kernel": conv(f"up.up{f}.1.weight")}
    params["pred"] = {"kernel": conv("pred.conv.weight"), "bias": vec("pred.conv.bias")}
    return {"params": params, "batch_stats": stats}


def variables_to_state_dict(
    variables: Mapping[str, Any], *, preset: str | UNet = "pano3d"
) -> dict[str, np.ndarray]:
    """Flax variables → Pano3D state dict as NumPy arrays (float32; ``num_batches_tracked`` int64 0)."""
    model = _as_model(preset)
    params, stats = variables["params"], variables["batch_stats"]
    expected_names = {n for n, _ in _blocks(model)} | {f"up{f}" for f in model.features} | {"pred"}
    if set(params) != expected_names:
        raise ValueError(
            f"variables do not match the UNet (features={tuple(model.features)}, "
            f"bottleneck={model.bottleneck}): missing {sorted(expected_names - set(params))}, "
            f"unexpected {sorted(set(params) - expected_names)}"
        )

    def conv(k):
        return np.ascontiguousarray(np.asarray(k, np.float32).transpose(3, 2, 0, 1))

    sd: dict[str, np.ndarray] = collections.OrderedDict()
    for f in model.features:
        for i in range(2):
            _export_block(sd, params, stats, f"enc{f}_{i}", f"enc.enc_block{f}.enc{f}_{i}", conv)
    for f in model.features:
        sd[f"down.down{f}.filter"] = np.tile(_BLUR[None, None], (f, 1, 1, 1)).astype(np.float32)
    for i in range(2):
        _export_block(sd, params, stats, f"bottleneck{i}", f"bottleneck.bottleneck{i}", conv)
    for f in reversed(model.features):
        sd[f"up.up{f}.1.weight"] = conv(params[f"up{f}"]["kernel"])
        for i in range(2):
            _export_block(sd, params, stats, f"dec{f}_{i}", f"dec.dec_block{f}.dec{f}_{i}", conv)
    sd["pred.conv.weight"] = conv(params["pred"]["kernel"])
    sd["pred.conv.bias"] = np.asarray(params["pred"]["bias"], np.float32)
    expected = expected_state_dict_shapes(model)
    for k, v in sd.items():
        if k in expected and tuple(v.shape) != expected[k]:
            raise ValueError(f"variable for {k}: expected shape {expected[k]}, got {v.shape}")
    return sd


def _export_block(sd, params, stats, name, prefix, conv) -> None:
    p, s = params[name], stats[name]
    bn = f"{prefix}.activation.bn"
    sd[f"{prefix}.conv.weight"] = conv(p["conv"]["kernel"])
    sd[f"{prefix}.conv.bias"] = np.asarray(p["conv"]["bias"], np.float32)
    sd[f"{bn}.weight"] = np.asarray(p["bn"]["scale"], np.float32)
    sd[f"{bn}.bias"] = np.asarray(p["bn"]["bias"], np.float32)
    sd[f"{bn}.running_mean"] = np.asarray(s["bn"]["mean"], np.float32)
    sd[f"{bn}.running_var"] = np.asarray(s["bn"]["var"], np.float32)
    sd[f"{bn}.num_batches_tracked"] = np.asarray(0, np.int64)


def export_torch_state_dict(
    variables: Mapping[str, Any], *, preset: str | UNet = "pano3d"
) -> collections.OrderedDict:
    """Flax variables → a torch state dict with Pano3D key names, loadable strictly by
    the original ``UNet.load_state_dict`` (and by :func:`load_torch_checkpoint`)."""
    torch = _torch()
    sd = variables_to_state_dict(variables, preset=preset)
    return collections.OrderedDict((k, torch.from_numpy(np.array(v))) for k, v in sd.items())


def load_torch_checkpoint(
    path: str | os.PathLike, *, preset: str | UNet = "pano3d", strict: bool = True
) -> dict[str, Any]:
    """Read a Pano3D UNet torch checkpoint into Flax ``{"params", "batch_stats"}``.

    Accepts a raw state dict, a dict with a ``"state_dict"`` key (Pano3D's release)
    or a pickled whole ``nn.Module`` (``unet_release.pth``), in torch's zip or legacy
    format. Plain state dicts are read with ``torch.load(weights_only=True)``; a
    whole module falls back to the restricted unpickler described in the module
    docstring, which never runs code from the file. A TorchScript archive is refused
    (``ValueError``), as is a pickle that names a refused global. See
    :func:`state_dict_to_variables` for what ``strict`` checks.
    """
    torch = _torch()
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no torch checkpoint at {path}")
    # One open file for the checks and the load: what was checked is what is read.
    with open(path, "rb") as f:
        if _is_torchscript(f):
            raise ValueError(
                f"refusing {path}: a TorchScript archive, whose own code would run while "
                "loading; save its state_dict() with torch.save and convert that"
            )
        obj = _read(torch, f, path)
    return state_dict_to_variables(_extract_state_dict(obj, path), preset=preset, strict=strict)


def _is_torchscript(f) -> bool:
    """Whether ``f`` is a zip archive with TorchScript's ``constants.pkl`` record (torch's
    own test, ``torch.serialization._is_torchscript_zip``, on the same records)."""
    import zipfile

    f.seek(0)
    try:
        if not zipfile.is_zipfile(f):
            return False
        f.seek(0)
        with zipfile.ZipFile(f) as z:
            # torch names a record by its path below the archive's top folder.
            records = {n.split("/", 1)[-1] for n in z.namelist()}
    except (zipfile.BadZipFile, OSError, ValueError):
        return False  # not a readable zip: torch.load says what is wrong with it
    finally:
        f.seek(0)
    return "constants.pkl" in records or any(r.startswith("code/") for r in records)


def _read(torch, f, path: str) -> Any:
    with warnings.catch_warnings():
        # torch warns about weights_only and, for legacy files, about module source code
        # that stand-ins do not have; neither is the user's concern here.
        warnings.simplefilter("ignore")
        try:
            return torch.load(f, map_location="cpu", weights_only=True)
        except Exception:  # noqa: BLE001 - anything beyond plain tensors: the stand-ins
            f.seek(0)
        try:
            return torch.load(
                f, map_location="cpu", weights_only=False, pickle_module=_restricted_pickle()
            )
        except _Refused as err:
            raise ValueError(f"refusing {path}: {err} (nothing from the file was run)") from None
        except Exception as err:  # noqa: BLE001 - a corrupt or foreign file
            raise ValueError(f"cannot read torch checkpoint {path}: {_one_line(err)}") from None


def _one_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__


def _extract_state_dict(obj: Any, path: str) -> dict[str, Any]:
    torch = _torch()
    if isinstance(obj, Mapping) and "state_dict" in obj and isinstance(obj["state_dict"], Mapping):
        obj = obj["state_dict"]
    if isinstance(obj, _StandIn):
        obj = _module_tensors(obj)
    if isinstance(obj, torch.nn.Module):  # only reachable if a caller passes a real module
        obj = obj.state_dict()
    if not isinstance(obj, Mapping) or not all(
        isinstance(v, torch.Tensor | np.ndarray) for v in obj.values()
    ):
        raise ValueError(
            f"{path} holds {type(obj).__name__}, expected a state dict, a dict with "
            "'state_dict', or a pickled nn.Module"
        )
    return dict(obj)


def _to_numpy(v) -> np.ndarray:
    if isinstance(v, np.ndarray):
        return v
    return v.detach().cpu().numpy()


# --- restricted unpickling of whole modules -----------------------------------------


class _StandIn:
    """Inert replacement for any class the restricted unpickler does not trust."""

    _qualname = "?"
    dump_patches = False  # torch's legacy loader would otherwise write .patch files

    def __init__(self, *args, **kwargs):
        self._args, self._kwargs = args, kwargs

    def __new__(cls, *args, **kwargs):
        return object.__new__(cls)

    def __setstate__(self, state):
        if isinstance(state, tuple) and len(state) == 2:  # (dict, slots) form
            state = {**(state[0] or {}), **(state[1] or {})}
        if isinstance(state, dict):
            self.__dict__.update(state)
        else:
            self.__dict__["_state"] = state

    # Stand-ins for containers (e.g. a custom dict subclass) may get items appended.
    def __setitem__(self, key, value):
        self.__dict__.setdefault("_items", {})[key] = value

    def append(self, value):
        self.__dict__.setdefault("_list", []).append(value)

    def extend(self, values):
        self.__dict__.setdefault("_list", []).extend(values)


def _safe_reconstructor(cls, base, state):
    # copyreg._reconstructor would call base.__new__/__init__; stand-ins need neither.
    if isinstance(cls, type) and issubclass(cls, _StandIn):
        obj = cls.__new__(cls)
        if state is not None:
            obj.__dict__["_state"] = state
        return obj
    raise _Refused(f"its pickle reconstructs {cls!r}, which no checkpoint needs")


def _stand_in(module: str, name: str) -> type:
    return type(name, (_StandIn,), {"_qualname": f"{module}.{name}"})


#: Modules that hold no model class: a global from one of them in a checkpoint can only
#: be there to run something (``os.system``, ``builtins.exec``, ...), so the load stops
#: with its name. (Any other unknown global becomes an inert stand-in, safe either way;
#: ``functools``, ``_codecs`` and the like do occur in real pickled modules.)
_REFUSED_MODULES = frozenset(
    "builtins os posix nt subprocess sys shutil importlib runpy pty socket ctypes pickle "
    "_pickle marshal code codeop webbrowser multiprocessing signal pydoc timeit pdb bdb "
    "zipimport asyncio shlex glob tempfile sysconfig site io _io".split()
)


class _Refused(pickle.UnpicklingError):
    """A pickle names a global that no checkpoint needs."""


def _restricted_pickle():
    """A ``pickle_module`` for ``torch.load`` whose ``Unpickler`` *and* ``load`` use the
    allow-list (torch's legacy format reads its first pickles with ``load``)."""
    import types

    torch = _torch()
    allowed = {
        ("collections", "OrderedDict"): collections.OrderedDict,
        ("builtins", "set"): set,
        ("builtins", "frozenset"): frozenset,
        ("torch", "Size"): torch.Size,
        ("torch", "device"): torch.device,
        ("torch.nn.parameter", "Parameter"): torch.nn.Parameter,
        ("torch.serialization", "_get_layout"): torch.serialization._get_layout,
        # protocol 0/1 pickles build objects with it; ours makes stand-ins only
        ("copyreg", "_reconstructor"): _safe_reconstructor,
    }
    # Only the rebuild functions of plain tensors and parameters: the others call
    # functions named in the pickle (_rebuild_from_type_v2) or reach for devices.
    for name in (
        "_rebuild_tensor",
        "_rebuild_tensor_v2",
        "_rebuild_tensor_v3",
        "_rebuild_parameter",
        "_rebuild_parameter_with_state",
    ):
        if hasattr(torch._utils, name):
            allowed[("torch._utils", name)] = getattr(torch._utils, name)
    for name in dir(torch):
        value = getattr(torch, name, None)
        if isinstance(value, torch.dtype | torch.layout):
            allowed[("torch", name)] = value

    class Unpickler(pickle.Unpickler):
        def find_class(self, module, name):
            if (module, name) in allowed:
                return allowed[(module, name)]
            if module.split(".")[0] in _REFUSED_MODULES or not name.isidentifier():
                raise _Refused(f"its pickle calls {module}.{name}, which no checkpoint needs")
            return _stand_in(module, name)

    def load(file, **kwargs):
        return Unpickler(file, **kwargs).load()

    mod = types.ModuleType("jpanocal_restricted_pickle")
    mod.Unpickler = Unpickler
    mod.load = load
    mod.UnpicklingError = pickle.UnpicklingError
    return mod


def _module_tensors(root: _StandIn) -> dict[str, Any]:
    """``state_dict()`` of an unpickled module stand-in: ``_parameters``, persistent ``_buffers``."""
    torch = _torch()
    out: dict[str, Any] = collections.OrderedDict()

    def walk(node, prefix, depth):
        if depth > 64:
            raise ValueError("module tree deeper than 64 levels")
        d = getattr(node, "__dict__", {})
        non_persistent = d.get("_non_persistent_buffers_set", ()) or ()
        non_persistent = set(non_persistent) if isinstance(non_persistent, set | list) else set()
        for key in ("_parameters", "_buffers"):
            for name, t in (d.get(key) or {}).items():
                if t is None or (key == "_buffers" and name in non_persistent):
                    continue
                if not isinstance(t, torch.Tensor):
                    raise ValueError(f"{prefix}{name} is {type(t).__name__}, not a tensor")
                out[prefix + name] = t
        for name, child in (d.get("_modules") or {}).items():
            if child is not None:
                walk(child, f"{prefix}{name}.", depth + 1)

    walk(root, "", 0)
    if not out:
        raise ValueError("the pickled object holds no module parameters or buffers")
    return out


__all__ = [
    "PRESETS",
    "StateDictMismatchError",
    "expected_state_dict_shapes",
    "export_torch_state_dict",
    "load_torch_checkpoint",
    "state_dict_to_variables",
    "variables_to_state_dict",
]
