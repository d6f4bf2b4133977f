"""Do the paper's terms point where the truth does? The cosine between each objective's
gradient and the supervised bound's, on the same batch (issue 40, item 3's diagnostic).

Per domain and room: one batch of up to four of the room's panoramas, as they are (no
augmented views, so every objective sees the same images and the truth is the batch's
own depth). For each objective (``--objectives``: the stretch, Chamfer and normal terms
alone, ``ours``' weighted sum, or any method of the registry) the gradient of
``calibrate.step.batch_loss`` with respect to every parameter is compared with ``gt``'s
(the same batch, key and network): ``cos = <g, g_gt> / (|g| |g_gt|)``. +1: the objective
moves the network exactly as the truth would, at first order; 0: orthogonal; −1: against
it. An objective silent on the batch (the stretch term where its trigger does not fire)
has no gradient: its cosine is left out (NaN) and counted as silent.

``--steps K`` repeats the measurement after K steps of ``--method`` (default ``ours``,
online over the room's cameras at the run's lr): whether the alignment holds as the
network moves.

    PYTHONPATH=. python experiments/gradient_alignment.py --domains dataset small large source --rooms 3 --cameras 4
"""

from __future__ import annotations

import json
import sys

import _common as E
import jax
import jax.numpy as jnp
import numpy as np
from paper_tables import CONTROL_SEED

from jpanocal import calibrate as C
from jpanocal.calibrate import step as S

#: The objectives compared with ``gt`` by default: each term alone, then Eq. 1.
OBJECTIVES = ("stretch-only", "chamfer-only", "normal-only", "ours")


def tree_cosine(a, b) -> float:
    """Cosine of two pytrees of arrays as one flat vector each (float64 sums); NaN where
    either is zero (no direction)."""
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    dot = sum(float(jnp.vdot(x, y)) for x, y in zip(la, lb, strict=True))
    na = np.sqrt(sum(float(jnp.vdot(x, x)) for x in la))
    nb = np.sqrt(sum(float(jnp.vdot(y, y)) for y in lb))
    return dot / (na * nb) if na > 0 and nb > 0 else float("nan")


def gradient(model, cfg, state, batch, key):
    """``batch_loss``'s gradient with respect to the parameters (jitted once per config)."""
    return _grad_fn(model, cfg)(state.params, state, batch, key)


_GRADS: dict = {}


def _grad_fn(model, cfg):
    if (model, cfg) not in _GRADS:
        loss = lambda p, st, b, k: S.batch_loss(model, cfg, p, st, b, k)[0]
        _GRADS[model, cfg] = jax.jit(jax.grad(loss))
    return _GRADS[model, cfg]


def alignment(model, configs: dict, state, batch, key, *, reference: str = "gt") -> dict:
    """``{name: cos(g_name, g_reference)}`` on one batch and key (:func:`tree_cosine`)."""
    g_ref = gradient(model, configs[reference], state, batch, key)
    return {
        name: tree_cosine(gradient(model, cfg, state, batch, key), g_ref)
        for name, cfg in configs.items()
        if name != reference
    }


def room_rows(model, variables, configs, room, *, steps: int, method_cfg, seed: int) -> list:
    """The cosines on the room's first four panoramas at step 0 and, with ``steps``, after
    ``steps`` online steps of ``method_cfg`` over the room."""
    batch = jax.tree.map(jnp.asarray, C.make_batch(room, list(range(min(4, len(room)))), 4))
    batch.pop("aug")  # no augmented views: every objective on the same images
    key = jax.random.key(seed)
    state = S.init_state(variables, configs["gt"])
    rows = [{"step": 0, **alignment(model, configs, state, batch, key)}]
    if steps:
        res = C.calibrate_online(
            model, variables, room, method_cfg, key=key, progress=False, stop_after=steps
        )
        moved = S.init_state(res.variables, configs["gt"])
        rows.append({"step": steps, **alignment(model, configs, moved, batch, key)})
    return rows


def summary(rows: list[dict], names) -> dict:
    """Per objective and step: mean, min and max over rooms of the finite cosines, and how
    many rooms had no gradient (silent)."""
    out = {}
    for step in sorted({r["step"] for r in rows}):
        mine = [r for r in rows if r["step"] == step]
        for n in names:
            v = np.array([r[n] for r in mine], np.float64)
            ok = v[np.isfinite(v)]
            out[f"{n}@{step}"] = {
                "mean": float(ok.mean()) if ok.size else float("nan"),
                "min": float(ok.min()) if ok.size else float("nan"),
                "max": float(ok.max()) if ok.size else float("nan"),
                "rooms": int(ok.size),
                "silent": int(v.size - ok.size),
            }
    return out


def main(argv=None) -> int:
    p = E.parser("gradient_alignment", __doc__.splitlines()[0])
    p.add_argument("--objectives", nargs="+", default=list(OBJECTIVES))
    p.add_argument("--steps", type=int, default=0, help="measure again after this many steps")
    p.add_argument("--method", default="ours", help="the method those steps run")
    args = p.parse_args(argv)
    model, variables, _ = E.load_at_size(args)
    names = list(args.objectives)
    configs = {n: E.config(args, n) for n in [*names, "gt"]}
    method_cfg = E.config(args, args.method)
    out = {"env": E.environment(), "args": vars(args) | {"out": str(args.out)}, "domains": {}}
    print("| domain | objective | step | cos with gt: mean [min, max] | rooms | silent |")
    print("|---|---|---|---|---|---|")
    for domain in args.domains or ["dataset", "small", "large", "source"]:
        seed = args.seed + CONTROL_SEED if domain == "source" else None
        rows = []
        for r, room in enumerate(E.rooms(args, domain, seed=seed).values()):
            rows += [
                {**row, "room": r}
                for row in room_rows(
                    model,
                    variables,
                    configs,
                    room,
                    steps=args.steps,
                    method_cfg=method_cfg,
                    seed=args.seed + r,
                )
            ]
        s = summary(rows, names)
        out["domains"][domain] = {"rows": rows, "summary": s}
        for k, v in s.items():
            name, step = k.split("@")
            print(
                f"| {domain} | {name} | {step} | {v['mean']:+.2f} [{v['min']:+.2f}, "
                f"{v['max']:+.2f}] | {v['rooms']} | {v['silent']} |",
                flush=True,
            )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "gradient_alignment.json").write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
