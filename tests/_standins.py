"""Networks for the calibration tests.

* :func:`pretrained_model_and_variables`: the bundled source-domain model, the
  well-conditioned start for tests that check what calibration *does*;
* :func:`mini_model`: a 2-conv network with BatchNorm and a ReLU head, cheap to compile,
  so that one step of every method can be checked within the test budget.

(During development this module also held stand-ins for the layers other branches
were landing; they were removed once those layers reached main.)
"""

from __future__ import annotations

import jax.numpy as jnp


def mini_model():
    """A 2-conv network with BatchNorm and a ReLU head: cheap to compile, so every
    method's step can be checked; the bundled UNet covers the rest."""
    import flax.linen as nn

    class Mini(nn.Module):
        @nn.compact
        def __call__(self, x, train: bool = False):
            y = nn.relu(nn.Conv(4, (3, 3))(x))
            y = nn.BatchNorm(use_running_average=not train, momentum=0.9)(y)
            z = nn.relu(nn.Conv(4, (3, 3), strides=(2, 2))(y))
            z = nn.BatchNorm(use_running_average=not train, momentum=0.9)(z)
            z = jnp.repeat(jnp.repeat(z, 2, axis=1), 2, axis=2)
            out = nn.Conv(1, (1, 1), bias_init=nn.initializers.constant(2.0))(
                jnp.concatenate([y, z], -1)
            )
            return nn.relu(out[..., 0])

    model = Mini()
    return model


def mini_with_room(h: int = 16, w: int = 32, *, cameras: int = 2, seed: int = 3):
    """:func:`mini_model`, its variables (key 0) and one synthetic source room of
    ``cameras`` panoramas at ``h × w`` (one ray sample per pixel: cheap to render)."""
    import jax

    from jpanocal.data import synthetic

    model = mini_model()
    variables = dict(model.init(jax.random.key(0), jnp.zeros((1, h, w, 3)), train=False))
    room = synthetic.make_panoramas(
        "source", n_rooms=1, cameras_per_room=cameras, h=h, w=w, seed=seed, samples=1
    )
    return model, variables, room


def native_checkpoint(path, h: int, w: int) -> str:
    """The bundled weights saved at ``path`` as a checkpoint whose meta records a native
    size of ``h``×``w`` (tests that run the CLI or an experiment at a small size)."""
    from jpanocal.models import checkpoint

    model, variables = pretrained_model_and_variables()
    checkpoint.save_checkpoint(
        path,
        model=model,
        params=variables["params"],
        batch_stats=variables["batch_stats"],
        extra={"h": h, "w": w},
    )
    return str(path)


def pretrained_model_and_variables():
    """The bundled ``synthetic-small`` model and its variables.

    Tests that assert that calibration lowers its loss start here, not from a random
    initialisation. A random-init UNet predicts ~1 mm depth everywhere; Adam then
    either drifts at random or finds the loss's trivial minimum (zero depth, empty
    masks, zero loss). Over 12 steps the outcome flipped with last-bit changes of the
    weights, and with the training key. From the trained model at the paper's
    learning rate (1e-4), 12 online steps lowered the fixed-batch loss by 5–25 % for
    each of training keys 0–5, and 6 offline steps by 14–23 % for keys 0–3 (measured
    2026-12-15, the ``large`` room at 32×64).
    """
    from jpanocal.models import load_pretrained

    model, variables, _ = load_pretrained("synthetic-small")
    return model, variables
