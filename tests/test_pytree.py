"""The configuration pytrees: each field's kind and rules are declared once, and everything else
(the static/leaf split, the checks, the lists the sweeps read) follows from the declaration."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnmpc import geometry, nmpc, params, predictor, scenarios
from jaxnmpc._pytree import leaf, leaf_fields, pytree_dataclass, static, static_fields


@pytree_dataclass
class Knobs:
    """A new configuration class written the way the library's are."""

    horizon: int = static(3, minimum=1)
    mode: str = static("a", choices=("a", "b"))
    gain: jax.Array = leaf(1.0, shape=(), positive=True)
    bounds: jax.Array = leaf((0.0, 1.0), shape=(2,))
    free: jax.Array = 0.5  # inferred: a leaf, with no rules


def test_declared_kinds_split_the_tree():
    k = Knobs()
    assert static_fields(Knobs) == ("horizon", "mode")
    assert leaf_fields(Knobs) == ("gain", "bounds", "free")
    assert leaf_fields(Knobs, shape=()) == ("gain",)
    leaves, treedef = jax.tree.flatten(k)
    assert len(leaves) == 3
    # a static field is aux data: a different value is a different program
    assert jax.tree.structure(k.replace(horizon=4)) != treedef
    assert jax.tree.structure(k.replace(gain=2.0)) == treedef
    assert isinstance(k.gain, jax.Array) and k.bounds.shape == (2,)
    # a weakly typed array is made strong: its weak type would be a second program's signature
    weak = jnp.asarray(2.0)
    assert weak.weak_type and not k.replace(gain=weak).gain.weak_type
    assert jax.tree.map(jax.typeof, k.replace(gain=weak)) == jax.tree.map(jax.typeof,
                                                                          k.replace(gain=2.0))


@pytest.mark.parametrize("change, message", [
    (dict(horizon=0), r"Knobs\.horizon: expected an int >= 1"),
    (dict(horizon=2.0), r"Knobs\.horizon: expected an int"),
    (dict(mode="c"), r"Knobs\.mode: expected one of \('a', 'b'\)"),
    (dict(gain=0.0), r"Knobs\.gain: must be > 0"),
    (dict(gain=np.nan), r"Knobs\.gain: must be finite"),
    (dict(bounds=(0.0, 1.0, 2.0)), r"Knobs\.bounds: expected shape \(2,\)"),
])
def test_replace_checks_the_declared_rules(change, message):
    with pytest.raises(ValueError, match=message):
        Knobs().replace(**change)
    with pytest.raises(ValueError, match=message):
        Knobs(**change)


def test_unknown_fields_and_ambiguous_annotations_are_errors():
    with pytest.raises(TypeError, match=r"Knobs\.replace: unknown fields \['gian'\]"):
        Knobs().replace(gian=2.0)
    with pytest.raises(TypeError, match=r"Vague\.count: the annotation 'int \| None'"):
        @pytree_dataclass
        class Vague:  # noqa: F841 - the decorator is what is tested
            count: int | None = None


def test_traced_and_stacked_values_pass_unchecked():
    k = Knobs()
    # inside jit the leaves are tracers: replace must not look at them
    doubled = jax.jit(lambda g: k.replace(gain=2.0 * g).gain)(jnp.asarray(3.0))
    assert float(doubled) == 6.0
    # a batch of instances has extra leading axes; replace_stacked leaves it as given
    batch = jax.tree.map(lambda *x: jnp.stack(x), k, k)
    with pytest.raises(ValueError, match=r"Knobs\.gain: expected shape \(\)"):
        batch.replace(free=jnp.zeros(2))
    assert batch.replace_stacked(free=jnp.zeros(2)).gain.shape == (2,)


@pytest.mark.parametrize("cls", [nmpc.NMPCConfig, predictor.PredictorConfig, geometry.Sphere,
                                 geometry.Box, scenarios.Scenario,
                                 params.ArmParams])
def test_library_classes_declare_every_field(cls):
    """No field of the library's configuration classes is left to inference."""
    for f in dataclasses.fields(cls):
        assert f.metadata.get("kind") in ("static", "leaf"), f"{cls.__name__}.{f.name}"


def test_nmpc_field_lists_follow_the_declarations():
    names = {f.name for f in dataclasses.fields(nmpc.NMPCConfig)}
    lists = nmpc.STATIC + nmpc.JOINT_VECTORS + nmpc.SCALARS
    assert sorted(lists) == sorted(names)
    assert set(nmpc.JOINT_VECTORS) == {"v_min", "v_max", "qd_min", "qd_max"}
    config = nmpc.NMPCConfig.paper()
    for name in nmpc.SCALARS:
        value = getattr(config, name)
        assert value.shape == () if value is not None else name in ("steps_used", "moves_used")
    with pytest.raises(ValueError, match=r"NMPCConfig\.Nc: must be <= Np"):
        config.replace(Nc=6)
    with pytest.raises(ValueError, match=r"NMPCConfig\.v_min: must be < v_max"):
        config.replace(v_min=config.v_max)
