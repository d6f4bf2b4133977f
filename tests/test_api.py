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
    ("calibrate/step.py", name) for name in ("batch_terms", "batch_loss", "synthesized_images")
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
