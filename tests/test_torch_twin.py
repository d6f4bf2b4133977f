"""jpanocal's calibration step against its torch twin (issue 19, part 3).

The twin (``tests/torch_step_reference.py``) is the PyTorch original's step with a
kd-tree in place of PyTorch3D. Given the same weights (jpanocal's variables exported
into the torch UNet), images, poses, warped views and stretch factors (taken from
jpanocal's own step inputs at a fixed key), its loss terms and parameter gradients
must equal those of :func:`jpanocal.calibrate.step.batch_loss` for ``ours-original``.
Three panoramas at 32×64 (small preset): the trigger thresholds are set between their
``mean ln D̂`` so that one is a large scene, one a small one and one medium: every
branch of the stretch loss runs. About 45 s of CPU, most of it compiling jpanocal's step.
"""

from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")

import torch_reference as tr  # noqa: E402
import torch_step_reference as twin  # noqa: E402
import torch_unet_reference as tu  # noqa: E402

from jpanocal import calibrate as C  # noqa: E402
from jpanocal import losses, pipeline  # noqa: E402
from jpanocal.calibrate.terms import CHAMFER_STREAM, NORMAL_STREAM  # noqa: E402
from jpanocal.models import torch_import as ti  # noqa: E402
from jpanocal.models.unet import PRESETS  # noqa: E402

torch.set_num_threads(2)

H, W, B, PRESET = 32, 64, 3, "small"
TERMS = ("stretch", "chamfer", "normal")
COMPILER = {"xla_backend_optimization_level": 0}


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def build_case():
    """Everything both sides need, and jpanocal's loss, terms and gradients."""
    # The bundled checkpoint (small preset), a trained network: real clouds and normals.
    model, variables, _ = pipeline.load_model("synthetic-small")
    tm = tu.TorchUNet(*PRESETS[PRESET])
    tm.load_state_dict(ti.export_torch_state_dict(variables, preset=PRESET), strict=True)
    tm.eval()
    pans = pipeline.load_panoramas(
        pipeline.DataConfig(synthetic="large", h=H, w=W, rooms=1, cameras=B), progress=False
    )
    images = np.stack([np.asarray(p.image, np.float32) for p in pans])
    # Thresholds between the three mean ln D̂: one large scene, one small, one medium.
    with torch.no_grad():
        pred = twin.predict(tm, torch.from_numpy(images)).numpy()
    assert (pred > 0).all()  # at 32×64 it predicts valid depth everywhere
    m = np.sort(np.log(pred.reshape(B, -1)).mean(1))
    assert np.diff(m).min() > 0.02
    thresholds = (float(m[0] + m[1]) / 2, float(m[1] + m[2]) / 2)
    cfg = C.CalibConfig(method="ours-original", loss=C.LossConfig(stretch_thresholds=thresholds))
    state = C.init_state(variables, cfg)
    batch = {"image": jnp.asarray(images), "valid": jnp.ones((B,), bool)}
    key = jax.random.key(5)

    def inputs(params):
        # Exactly the step's: batch_terms' per-sample keys and Context.
        ctx = C.Context(
            model, cfg, params, state, batch, jax.random.split(key, B), batch["image"],
            features=False, terms=TERMS,
        )  # fmt: skip
        warped = {}
        for name, stream in (("chamfer", CHAMFER_STREAM), ("normal", NORMAL_STREAM)):
            R, t, res = ctx.warped(stream)
            warped[name] = (R, t, res.image, res.mask)
        ks, active = jax.vmap(
            lambda d: losses.stretch_factors(d, thresholds=thresholds)
        )(ctx.pred_sg)  # fmt: skip
        return warped, ks, active

    def loss(params):
        # C.batch_loss with every panorama valid: the mean of panorama_loss over
        # batch_terms (the step's gradient), here with each term per panorama and the
        # twin's inputs as aux, all in one compiled function (compiling dominates).
        t, _ = C.batch_terms(model, cfg, params, state, batch, key)
        per, values = jax.vmap(lambda x: C.panorama_loss(x, cfg.loss))(t)
        return jnp.mean(per), (per, values, inputs(params))

    compiled = jax.jit(jax.value_and_grad(loss, has_aux=True), compiler_options=COMPILER)
    (value, (per, values, ins)), grads = compiled(state.params)
    warped, ks, active = jax.tree_util.tree_map(np.asarray, ins)
    jp = {
        "loss": float(value),
        "per": np.asarray(per),
        "terms": {k: np.asarray(v) for k, v in values.items()},
        # In the torch layout and names (the exporter maps any params-shaped tree).
        "grads": ti.export_torch_state_dict(
            {"params": grads, "batch_stats": state.batch_stats}, preset=PRESET
        ),
    }
    return {
        "tm": tm,
        "images": images,
        "warped": warped,
        "ks": ks,
        "active": active,
        "thresholds": thresholds,
        "jp": jp,
    }


@pytest.fixture(scope="module")
def case():
    return build_case()


def _twin(case, dtype=torch.float32):
    tm = copy.deepcopy(case["tm"]).to(dtype)
    ref = copy.deepcopy(tm)
    for p in ref.parameters():
        p.requires_grad_(False)

    def t(x):
        x = torch.from_numpy(np.array(x))
        return x.to(dtype) if x.is_floating_point() else x

    warped = {name: tuple(t(x) for x in w) for name, w in case["warped"].items()}
    ks = [
        tuple(float(k) for k in kk) if on else ()
        for kk, on in zip(case["ks"], case["active"], strict=True)
    ]
    loss, terms = twin.batch_loss(tm, ref, t(case["images"]), warped=warped, ks=ks)
    loss.backward()
    grads = {n: p.grad.numpy() for n, p in tm.named_parameters()}
    return float(loss.detach()), {k: v.detach().numpy() for k, v in terms.items()}, grads, ks


def test_stretch_triggers_on_every_branch(case):
    # The setup really exercises a large, a small and a medium scene, and the twin's own
    # trigger agrees with jpanocal's.
    assert sorted(case["active"].tolist()) == [False, True, True]
    got = sorted(tuple(np.asarray(kk, np.float64).round(5)) for kk in case["ks"])
    assert got == [(0.8, 0.64), (1.0, 1.0), (1.25, 1.5625)]
    pred = twin.predict(case["tm"], torch.from_numpy(case["images"])).detach()
    for d, kk, on in zip(pred, case["ks"], case["active"], strict=True):
        got = twin.stretch_factors(d, case["thresholds"])
        assert (len(got) > 0) == bool(on)
        if on:
            np.testing.assert_allclose(got, kk, rtol=1e-6)


def test_loss_terms_match_jpanocal(case):
    loss, terms, _, _ = _twin(case)
    jp = case["jp"]
    for name in TERMS:
        got, want = terms[name], jp["terms"][name]
        ok = want != 0
        # Zero exactly where jpanocal's is (the stretch loss of the medium scene).
        assert np.array_equal(got == 0, ~ok), name
        err = np.abs(got[ok] - want[ok]) / np.abs(want[ok])
        print(f"{name}: max relative error {err.max():.2e}")
        assert err.max() < 1e-5, name
    per = sum(twin.WEIGHTS[n] * terms[n] for n in TERMS)
    np.testing.assert_allclose(per, jp["per"], rtol=1e-5)
    print(f"loss: relative error {abs(loss - jp['loss']) / abs(jp['loss']):.2e}")
    np.testing.assert_allclose(loss, jp["loss"], rtol=1e-5)


def test_parameter_gradients_match_jpanocal(case):
    """Per parameter tensor, ``‖g − g_torch‖ / ‖g_torch‖ < 1e-5``, both in float32.

    Measured (2-core CPU): max 7.2e-6 (``dec8_0.conv.weight``), 3.3e-6 over all parameters
    at once. jpanocal's side is compiled without XLA's backend optimisations (COMPILER:
    32 s instead of 55 s of CPU to compile the step's value and gradient). The optimised
    build computes the same function in another float32 rounding: it measured 1.2e-5 on
    that one tensor (where it is itself 1.2e-5 from the torch twin run in float64, while
    torch float32 is 6.0e-6 from it) and ≤ 8.5e-6 on every other. That is float32
    summation order over the 6144 positions of a weight gradient, not a different
    function; 1e-5 is kept, at the unoptimised build's rounding.
    """
    _, _, grads, _ = _twin(case)
    want = {n: g.numpy() for n, g in case["jp"]["grads"].items()}
    assert set(grads) == {n for n, _ in case["tm"].named_parameters()} <= set(want)
    errs = {n: _rel(g, want[n]) for n, g in grads.items()}
    worst = sorted(errs.items(), key=lambda kv: -kv[1])[:5]
    print("largest relative gradient errors:", ", ".join(f"{n} {e:.2e}" for n, e in worst))
    assert max(errs.values()) < 1e-5, worst
    flat = lambda gs: np.concatenate([np.ravel(gs[n]) for n in grads])
    assert _rel(flat(grads), flat(want)) < 5e-6


def test_geometric_losses_match_brute_force_reference(case):
    """The twin's kd-tree losses equal tests/torch_reference.py's brute-force ones."""
    w = case["warped"]
    pred = twin.predict(case["tm"], torch.from_numpy(case["images"])).detach()
    for i in range(B):
        src, ok = twin.backproject(pred[i])
        src = src[ok]
        R, t, image, mask = (torch.from_numpy(np.array(x[i])) for x in w["normal"])
        tgt, t_ok = twin.backproject(twin.predict(case["tm"], image[None]).detach()[0])
        tgt = tgt[t_ok & mask.reshape(-1)]
        np.testing.assert_allclose(
            twin.chamfer_loss(src, R, t, tgt), tr.chamfer_one_way(src, R, t, tgt), rtol=1e-6
        )
        np.testing.assert_allclose(
            twin.normal_loss(src, R, t, tgt), tr.normal_loss(src, R, t, tgt), rtol=1e-5
        )


def test_twin_warp_and_stretch_match_jpanocal(case):
    """The twin's own rendering (its augmentation and warped views in the benchmark)."""
    from jpanocal import stretch, warp

    pred = twin.predict(case["tm"], torch.from_numpy(case["images"])).detach()
    R, t = (torch.from_numpy(np.array(x)) for x in case["warped"]["chamfer"][:2])
    ks = (0.64, 1.5625, 2.2)

    def jp(image, depth, R, t):
        res = warp.warp(image, depth, R, t)
        st = [(stretch.stretch_image(image, k), stretch.stretch_depth(depth, k)) for k in ks]
        return res.image, res.mask, st

    want = jax.jit(jax.vmap(jp), compiler_options=COMPILER)(
        case["images"], pred.numpy(), R.numpy(), t.numpy()
    )
    for i in range(B):
        image, depth = torch.from_numpy(case["images"][i]), pred[i]
        got, mask = twin.warp_soft(image, depth, R[i], t[i])
        # Splat corners and holes are thresholds of float32 coordinates: measured equal.
        assert np.array_equal(mask.numpy(), np.asarray(want[1][i]))
        np.testing.assert_allclose(got.numpy(), np.asarray(want[0][i]), atol=1e-5)
        for k, (st_image, st_depth) in zip(ks, want[2], strict=True):
            np.testing.assert_allclose(twin.stretch_image(image, k), st_image[i], atol=1e-5)
            np.testing.assert_allclose(twin.stretch_depth(depth, k), st_depth[i], rtol=1e-5)


def test_twin_step_updates_the_network():
    """TwinStep (what the benchmark times): augmentation, losses, backward and Adam run."""
    tm = tu.randomize(tu.TorchUNet(*PRESETS["tiny"]), seed=2, h=H, w=W, batch=2)
    with torch.no_grad():
        tm.pred.conv.bias.add_(1.0)  # depth ≈ 3 m: the stretch loss fires
    before = [p.detach().clone() for p in tm.parameters()]
    step = twin.TwinStep(tm, lr=1e-3)
    images = torch.rand((2, H, W, 3), generator=torch.Generator().manual_seed(0))
    out = step.step(images, aug=[False, True])
    assert np.isfinite(out["loss"]) and out["stretch_on"] == 2
    assert all(out[name] > 0 for name in TERMS)
    moved = [not torch.equal(a, b) for a, b in zip(before, tm.parameters(), strict=True)]
    assert all(moved)
