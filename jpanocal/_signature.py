"""Signatures of thin wrappers that forward their arguments to another function."""

from __future__ import annotations

import inspect
from collections.abc import Callable

__all__ = ["bind", "forwards_to"]


def forwards_to(fn: Callable) -> Callable:
    """Show the parameters that a wrapper forwards to ``fn`` in its signature.

    The decorated function's ``*args`` stands for ``fn``'s positional parameters and its
    ``**kwargs`` for ``fn``'s keyword-only ones (those it does not name itself), so
    ``help``, ``inspect.signature`` and the docs list every parameter once, as ``fn``
    states it, with its default. The wrapper's own parameters and return annotation are
    kept. Nothing changes at call time: an argument ``fn`` does not take still raises
    ``TypeError`` (from ``fn``, or from :func:`bind`).
    """
    inner = list(inspect.signature(fn).parameters.values())

    def decorate(wrapper: Callable) -> Callable:
        sig = inspect.signature(wrapper)
        own = {p.name for p in sig.parameters.values()}
        params = []
        for p in sig.parameters.values():
            if p.kind is p.VAR_POSITIONAL:
                params += [q for q in inner if q.kind is q.POSITIONAL_OR_KEYWORD]
            elif p.kind is p.VAR_KEYWORD:
                params += [q for q in inner if q.kind is q.KEYWORD_ONLY and q.name not in own]
            else:
                params.append(p)
        positional = [p for p in params if p.kind is not p.KEYWORD_ONLY]
        keyword = [p for p in params if p.kind is p.KEYWORD_ONLY]
        wrapper.__signature__ = sig.replace(parameters=positional + keyword)
        return wrapper

    return decorate


def bind(fn: Callable, args: tuple, kwargs: dict) -> dict:
    """``fn``'s arguments by name, defaults filled in, for a call ``fn(*args, **kwargs)``."""
    bound = inspect.signature(fn).bind(*args, **kwargs)
    bound.apply_defaults()
    return dict(bound.arguments)
