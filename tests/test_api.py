"""API conventions as tests (dm_pix ``_src/api_test.py``; DESIGN.md §3, STYLE.md).

Over every public top-level function of the library:

* optional arguments are keyword-only;
* a function that takes a random ``key`` takes it first;
* nothing is wrapped in ``jax.jit`` at import: no jit decorator, no module-level
  ``jax.jit(...)``. The step factories (``calibrate.step.make_step``,
  ``calibrate.network``) build their jitted callables inside functions, which is allowed.

``KNOWN`` lists the functions that broke the first two rules when this test was written
(issue 13 asks for them to be fixed). It is a ratchet: a new offender fails, and so does
a listed one that has been fixed but not removed from the list.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "jpanocal"

#: (module path, function, rule) pairs exempt or still to fix; shrink it, never grow it.
KNOWN = {
    # Not to fix: the entry point keeps ``main(argv=None)``. The ``jpanocal`` console
    # script and ``python -m jpanocal.cli`` call it with no argument, the tests call
    # ``main([...])`` positionally (the argparse convention), so it stays positional.
    ("cli.py", "main", "optional positional"),
}
#: The jitted step's own calling convention, ``step(state, batch, key)``, which the
#: step factory's pieces share: the key goes last there on purpose (multinerf's
#: ``train_step(model, config, state, batch, key)``).
STEP_PIECES = {
    ("calibrate/step.py", name) for name in ("batch_terms", "batch_loss", "synthesized_batch")
}


def _modules():
    for path in sorted(ROOT.rglob("*.py")):
        yield str(path.relative_to(ROOT)), ast.parse(path.read_text(), str(path))


def _public_functions(tree):
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and not node.name.startswith("_"):
            yield node


def _violations() -> set[tuple[str, str, str]]:
    found = set()
    for mod, tree in _modules():
        for fn in _public_functions(tree):
            args = fn.args
            positional = [a.arg for a in args.posonlyargs + args.args]
            if args.defaults:
                found.add((mod, fn.name, "optional positional"))
            if "key" in positional and positional[0] != "key":
                if (mod, fn.name) not in STEP_PIECES:
                    found.add((mod, fn.name, "key not first"))
    return found


def test_the_scan_sees_the_library():
    names = {(mod, fn.name) for mod, tree in _modules() for fn in _public_functions(tree)}
    assert ("warp.py", "warp") in names and ("calibrate/step.py", "make_step") in names
    assert len(names) > 100


def test_optional_arguments_are_keyword_only_and_keys_come_first():
    found = _violations()
    new = sorted(found - KNOWN)
    fixed = sorted(KNOWN - found)
    assert not new, f"breaks the API conventions (DESIGN.md §3): {new}"
    assert not fixed, f"fixed: remove from tests/test_api.py KNOWN: {fixed}"


def _is_jit(node) -> bool:
    target = node.func if isinstance(node, ast.Call) else node
    text = ast.unparse(target)
    return text in ("jax.jit", "jit", "jax.pmap") or text.endswith("partial(jax.jit")


def test_nothing_is_jitted_at_import():
    offenders = []
    for mod, tree in _modules():
        for node in tree.body:
            decorators = getattr(node, "decorator_list", [])
            for d in decorators:
                base = d.func if isinstance(d, ast.Call) else d
                if _is_jit(base) or (isinstance(d, ast.Call) and any(map(_is_jit, d.args))):
                    offenders.append(f"{mod}:{node.lineno} @{ast.unparse(d)}")
            if isinstance(node, ast.Assign | ast.AnnAssign) and node.value is not None:
                for call in ast.walk(node.value):
                    if isinstance(call, ast.Call) and _is_jit(call):
                        offenders.append(f"{mod}:{node.lineno} {ast.unparse(node)[:60]}")
    assert not offenders, f"jitted at import (DESIGN.md §3): {offenders}"


# The thin wrappers that forward their arguments (``jpanocal._signature.forwards_to``):
# each must show every parameter of what it forwards to, once, with the same default,
# and no ``*args``/``**kwargs`` left over, or ``help()`` and the docs would hide them.
_CLOUD = ("src_points", "R", "t", "tgt_points", "tgt_mask")


def _forwarding():
    from jpanocal import augment, losses, results
    from jpanocal.data import synthetic

    # (wrapper, target, the wrapper's own parameters, its positional parameters in order)
    return [
        (losses.chamfer_loss, losses.chamfer_terms, {"direction"}, _CLOUD),
        (losses.normal_terms, losses.chamfer_terms, {"k"}, _CLOUD),
        (losses.normal_loss, losses.normal_terms, set(), _CLOUD),
        (losses.chamfer_and_normal_loss, losses.normal_terms, set(), _CLOUD),
        (
            augment.synthesize,
            augment.synthesis_params,
            {"image", "mode", "hole_fill"},
            ("key", "image", "depth"),
        ),
        (
            augment.synthesize_with_depth,
            augment.synthesis_params,
            {"image", "hole_fill"},
            ("key", "image", "depth"),
        ),
        (
            synthetic.make_dataset,
            synthetic.make_panoramas,
            {"root", "n_rooms", "seed", "area"},
            ("root", "domain"),
        ),
        (
            results.predictions_and_report,
            results.predict_every_panorama,
            {"out"},
            ("out", "model", "variables", "result", "panoramas"),
        ),
    ]


def test_forwarding_wrappers_show_every_parameter():
    import inspect

    for wrapper, target, own, positional in _forwarding():
        shown = inspect.signature(wrapper).parameters
        forwarded = inspect.signature(target).parameters
        name = wrapper.__qualname__
        assert not [p for p in shown.values() if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
        assert set(shown) == set(forwarded) | own, name
        for p in set(forwarded) - own:
            assert shown[p].default == forwarded[p].default, (name, p)
            assert shown[p].kind == forwarded[p].kind, (name, p)
        pos = [p.name for p in shown.values() if p.kind is p.POSITIONAL_OR_KEYWORD]
        assert tuple(pos) == positional, name


def test_forwarding_wrappers_still_reject_unknown_arguments():
    import jax.numpy as jnp
    import pytest

    from jpanocal import losses

    pts = jnp.zeros((4, 3))
    ok = jnp.ones((4,), bool)
    eye, zero = jnp.eye(3), jnp.zeros(3)
    for fn in (losses.chamfer_loss, losses.normal_loss, losses.chamfer_and_normal_loss):
        with pytest.raises(TypeError):
            fn(pts, eye, zero, pts, ok, gat=0.5)
    with pytest.raises(TypeError):  # a sixth positional argument
        losses.normal_loss(pts, eye, zero, pts, ok, ok)
