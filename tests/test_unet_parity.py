"""The Flax UNet equals the torch Pano3D UNet fed the same weights (issue 5 "Parity, proven")."""

from __future__ import annotations

import copy
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")

import torch_unet_reference as ref  # noqa: E402

from jpanocal.models import torch_import as ti  # noqa: E402
from jpanocal.models.unet import (  # noqa: E402
    PRESETS,
    antialiased_max_pool,
    count_params,
    create_model,
    init_variables,
    upsample_bilinear2x,
)

torch.set_num_threads(2)


def _rel_l2(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.fixture(scope="module", params=["small", "pano3d"])
def pair(request):
    preset = request.param
    features, bottleneck = PRESETS[preset]
    tm = ref.randomize(ref.TorchUNet(features, bottleneck), seed=3)
    variables = ti.state_dict_to_variables(tm.state_dict(), preset=preset)
    return preset, tm, create_model(preset), variables


def _image(h, w, seed=1, b=1):
    return np.random.default_rng(seed).uniform(0, 1, (b, h, w, 3)).astype(np.float32)


def _torch_forward(tm, x):
    """The torch model's exact function: float64 arithmetic on its float32 weights."""
    with torch.no_grad():
        xt = torch.from_numpy(x.astype(np.float64)).permute(0, 3, 1, 2).contiguous()
        return copy.deepcopy(tm).double()(xt)[:, 0].numpy()


def _torch32_forward(tm, x):
    """torch's own float32 forward (the float32 implementation users compare with)."""
    with torch.no_grad():
        xt = torch.from_numpy(x.astype(np.float32)).permute(0, 3, 1, 2).contiguous()
        return tm(xt)[:, 0].numpy()


#: A float32 implementation is held to its bound, or to this multiple of torch's own
#: float32 error on the same machine where that is larger: on the AMD EPYC of session 18
#: (no AVX-512) torch float32 itself is 1.37e-5 (forward, pano3d @ 256x512) and 7.1e-3
#: (input gradient, pano3d) relative from float64, where Flax float32 measured 1.19e-5 and
#: 7.0e-3; on the Intel Xeon of sessions 1-17, 7.3e-6 and ~3e-4 (the bounds below were set
#: there). The function is the same (test_float64_semantics_are_exact: 1e-9).
TORCH32_FACTOR = 1.5


def test_parameter_count_is_pano3d():
    tm = ref.TorchUNet(*PRESETS["pano3d"])
    assert sum(p.numel() for p in tm.parameters()) == 29_010_433
    model = create_model("pano3d")
    v = jax.eval_shape(lambda: init_variables(jax.random.key(0), model))
    assert count_params(v["params"]) == 29_010_433
    # BN running statistics are state, not parameters, in both frameworks.
    n_stats = sum(b.numel() for n, b in tm.named_buffers() if "running" in n)
    assert count_params(v["batch_stats"]) == n_stats


@pytest.mark.parametrize("size", [(64, 128), (256, 512)], ids=["64x128", "256x512"])
def test_forward_matches_torch(pair, size):
    preset, tm, model, variables = pair
    x = _image(*size)
    y_torch = _torch_forward(tm, x)
    y = np.asarray(jax.jit(model.apply)(variables, x))
    assert y.shape == y_torch.shape == (1, *size)
    # The randomised network gives depths of ~2 ± 0.7 m with few ReLU-clipped pixels,
    # so the bounds apply to a non-trivial output.
    assert 1.0 < float(np.median(y_torch)) < 4.0 and (y_torch > 0).mean() > 0.9
    # The reference is torch in float64 (the exact function of the weights), since
    # torch float32 is itself an approximation: measured on this network, torch
    # float32 is 2.5e-6 (small) to 7.3e-6 (pano3d @ 256x512) relative from it,
    # Flax float32 2.3e-6 to 8.9e-6.
    y32 = _torch32_forward(tm, x)
    assert _rel_l2(y, y_torch) < max(1e-5, TORCH32_FACTOR * _rel_l2(y32, y_torch))
    # Max abs: < 1e-4 m, as the issue asks, at 64x128. At 256x512 torch's own
    # float32 error reaches 1.2e-4 (small) and 1.6e-4 m (pano3d) on this network, so
    # no float32 implementation can meet 1e-4 there; 2.5e-4 m is the bound (Flax
    # measured 1.2e-4 and 1.5e-4). test_float64_semantics_are_exact proves the
    # functions equal.
    bound = 1e-4 if size == (64, 128) else 2.5e-4
    torch32 = float(np.abs(y32 - y_torch).max())
    assert np.abs(y - y_torch).max() < max(bound, TORCH32_FACTOR * torch32)


def test_float64_semantics_are_exact():
    """In float64 both implementations agree to rounding: the architecture is the same.

    Jitted only: op-by-op float64 execution of the small preset costs ~50 s here;
    eager execution of the model is covered by test_unet.py on the tiny preset.
    """
    tm = ref.randomize(ref.TorchUNet(*PRESETS["small"]), seed=5)
    variables = ti.state_dict_to_variables(tm.state_dict(), preset="small")  # exact float32 copy
    tm64 = copy.deepcopy(tm).double()
    x = _image(64, 128, seed=2).astype(np.float64)
    xt = torch.from_numpy(x).permute(0, 3, 1, 2).contiguous().requires_grad_(True)
    y_torch = tm64(xt)[:, 0]
    y_torch.sum().backward()
    g_torch = xt.grad.permute(0, 2, 3, 1).numpy()
    with jax.enable_x64(True):
        v64 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), variables)
        model = create_model("small", dtype=jnp.float64)
        y = np.asarray(jax.jit(model.apply)(v64, jnp.asarray(x)))
        g = np.asarray(jax.jit(jax.grad(lambda x: model.apply(v64, x).sum()))(jnp.asarray(x)))
    assert y.dtype == np.float64
    assert np.abs(y - y_torch.detach().numpy()).max() < 1e-9
    assert _rel_l2(g, g_torch) < 1e-10


def test_input_gradient_matches_torch(pair):
    """d(sum depth)/d(image) agrees with torch to < 1e-4 relative (small).

    The reference is torch in float64: torch's own float32 CPU backward is ~3e-4
    relative from it on this network (measured), Flax float32 7e-7 (small) and
    1.2e-4 (pano3d). The pano3d residual comes from near-ties in the 3x3 max-pools
    that float32 rounding breaks the other way, sending a pixel's gradient to its
    neighbour; hence 2e-4 there. In float64 the gradients agree to 1e-10
    (test_float64_semantics_are_exact).
    """
    preset, tm, model, variables = pair
    x = _image(64, 128, seed=4)
    xt = torch.from_numpy(x.astype(np.float64)).permute(0, 3, 1, 2).contiguous()
    xt.requires_grad_(True)
    copy.deepcopy(tm).double()(xt).sum().backward()
    g_torch = xt.grad.permute(0, 2, 3, 1).numpy()
    g = np.asarray(jax.jit(jax.grad(lambda x: model.apply(variables, x).sum()))(x))
    assert np.abs(g_torch).max() > 0
    xt32 = torch.from_numpy(x.astype(np.float32)).permute(0, 3, 1, 2).contiguous()
    xt32.requires_grad_(True)
    tm(xt32).sum().backward()
    g32 = xt32.grad.permute(0, 2, 3, 1).numpy()
    bound = 1e-4 if preset == "small" else 2e-4
    assert _rel_l2(g, g_torch) < max(bound, TORCH32_FACTOR * _rel_l2(g32, g_torch))


def test_exporter_round_trip(pair):
    preset, tm, model, variables = pair
    sd = ti.export_torch_state_dict(variables, preset=preset)
    fresh = ref.TorchUNet(*PRESETS[preset])
    fresh.load_state_dict(sd, strict=True)  # the torch side accepts every key
    for k, v in tm.state_dict().items():
        if k.endswith("num_batches_tracked"):
            continue
        assert torch.equal(fresh.state_dict()[k], v), k
    back = ti.state_dict_to_variables(sd, preset=preset)
    same = jax.tree_util.tree_map(np.array_equal, back, variables)
    assert all(jax.tree_util.tree_leaves(same))


def test_blocks_match_torch_ops():
    x = np.random.default_rng(0).normal(size=(2, 8, 12, 5)).astype(np.float32)
    xt = torch.from_numpy(x).permute(0, 3, 1, 2)
    up_t = torch.nn.functional.interpolate(xt, scale_factor=2.0, mode="bilinear")
    np.testing.assert_allclose(
        upsample_bilinear2x(x), up_t.permute(0, 2, 3, 1).numpy(), rtol=0, atol=1e-6
    )
    pool_t = ref.AntialiasedMaxPool2d(5)(xt)
    np.testing.assert_allclose(
        antialiased_max_pool(x), pool_t.permute(0, 2, 3, 1).numpy(), rtol=0, atol=1e-6
    )


def _tiny_sd():
    tm = ref.TorchUNet(*PRESETS["tiny"])
    return tm.state_dict()


def test_strict_mode_lists_every_problem():
    sd = _tiny_sd()
    del sd["pred.conv.bias"]
    del sd["enc.enc_block4.enc4_0.activation.bn.running_var"]
    sd["extra.weight"] = torch.zeros(2)
    sd["up.up8.1.weight"] = torch.zeros(8, 8, 1, 1)
    sd["down.down16.filter"] = torch.ones(16, 1, 3, 3)
    with pytest.raises(ValueError) as err:
        ti.state_dict_to_variables(sd, preset="tiny")
    msg = str(err.value)
    for name in (
        "pred.conv.bias",
        "enc.enc_block4.enc4_0.activation.bn.running_var",
        "extra.weight",
        "up.up8.1.weight: expected (8, 16, 1, 1), got (8, 8, 1, 1)",
        "down.down16.filter",
    ):
        assert name in msg


def test_non_strict_ignores_only_unexpected_keys():
    sd = _tiny_sd()
    sd["extra.weight"] = torch.zeros(2)
    v = ti.state_dict_to_variables(sd, preset="tiny", strict=False)
    assert "pred" in v["params"]
    with pytest.raises(ValueError, match="extra.weight"):
        ti.state_dict_to_variables(sd, preset="tiny")
    del sd["pred.conv.weight"]
    with pytest.raises(ValueError, match="missing.*pred.conv.weight"):
        ti.state_dict_to_variables(sd, preset="tiny", strict=False)


def test_wrong_preset_is_reported():
    with pytest.raises(ValueError, match="mis-shaped"):
        ti.state_dict_to_variables(_tiny_sd(), preset="small")


def test_loads_raw_wrapped_and_whole_module_checkpoints(tmp_path, monkeypatch):
    import types

    # The whole module's classes live in a module that is gone at load time, as the
    # original source tree is for users of unet_release.pth.
    fake = types.ModuleType("moai_gone_unet")
    monkeypatch.setitem(sys.modules, "moai_gone_unet", fake)
    classes = [ref.TorchUNet, ref.Conv2dBlock, ref.ReLUBN, ref.AntialiasedMaxPool2d, ref.Upsample2d]
    for cls in classes:
        setattr(fake, cls.__name__, type(cls.__name__, (cls,), {"__module__": "moai_gone_unet"}))
    tm = ref.randomize(ref.TorchUNet(*PRESETS["tiny"]), h=64, w=128, batch=2)
    for mod in tm.modules():
        if type(mod) in classes:
            mod.__class__ = getattr(fake, type(mod).__name__)
    torch.save(tm, tmp_path / "whole.pth")
    torch.save(tm, tmp_path / "legacy.pth", _use_new_zipfile_serialization=False)
    torch.save(tm.state_dict(), tmp_path / "raw.pth")
    torch.save({"state_dict": tm.state_dict(), "epoch": 3}, tmp_path / "wrapped.pth")
    monkeypatch.delitem(sys.modules, "moai_gone_unet")
    with pytest.raises(ModuleNotFoundError):  # what a plain torch.load does
        torch.load(tmp_path / "whole.pth", weights_only=False)
    names = ("raw", "wrapped", "whole", "legacy")
    loaded = [ti.load_torch_checkpoint(tmp_path / f"{n}.pth", preset="tiny") for n in names]
    for v in loaded[1:]:
        assert all(jax.tree_util.tree_leaves(jax.tree_util.tree_map(np.array_equal, v, loaded[0])))
    # ...and the raw state dict's tensors are the module's, bit for bit.
    sd = tm.state_dict()
    np.testing.assert_array_equal(loaded[2]["params"]["pred"]["bias"], sd["pred.conv.bias"].numpy())
    np.testing.assert_array_equal(
        loaded[3]["batch_stats"]["dec4_1"]["bn"]["var"],
        sd["dec.dec_block4.dec4_1.activation.bn.running_var"].numpy(),
    )


def test_restricted_unpickler_never_runs_code(tmp_path):
    import pickle

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    class Unknown:  # a global of a module the loader does not know: a stand-in
        def __reduce__(self):
            return (ref.TorchUNet, ("pwned",))

    (tmp_path / "evil.pkl").write_bytes(pickle.dumps({"x": Evil()}))
    (tmp_path / "unknown.pkl").write_bytes(pickle.dumps({"x": Unknown()}))
    restricted = ti._restricted_pickle()
    # A builtin is refused outright (tests/test_safety.py runs the CLI on such files).
    with open(tmp_path / "evil.pkl", "rb") as f, pytest.raises(pickle.UnpicklingError):
        restricted.Unpickler(f).load()
    with open(tmp_path / "unknown.pkl", "rb") as f:
        obj = restricted.load(f)  # load() is restricted too (torch's legacy format uses it)
    assert isinstance(obj["x"], ti._StandIn) and obj["x"]._args == ("pwned",)


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        ti.load_torch_checkpoint(tmp_path / "nope.pth", preset="tiny")
    (tmp_path / "bad.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot read torch checkpoint"):
        ti.load_torch_checkpoint(tmp_path / "bad.pth", preset="tiny")


def test_without_torch_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)
    with pytest.raises(ImportError, match=r"pip install jpanocal\[torch\]"):
        ti.load_torch_checkpoint("whatever.pth")
    with pytest.raises(ImportError, match=r"pip install jpanocal\[torch\]"):
        ti.export_torch_state_dict({}, preset="tiny")
