"""Per-backend defaults (darswin_jax.backend): one table, read when a model is traced, for the platform it runs on.

The models are abstract (`nnx.eval_shape`) and only traced (`jax.make_jaxpr`): which formulation was chosen shows in
the jaxpr's primitives (`custom_vjp_call`: the hand-written rules; `remat2`: a recomputed stage).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from darswin_jax import backend, models, sampling
from darswin_jax.train.inference import ModelSpec, _predict, data_mesh
from darswin_jax.train.loop import StepSpec, _train_step

TWO_STAGES = {"depths": (2, 2), "num_heads": (1, 1)}
PLAIN = {"hand_vjp": False, "remat": False, "fused_expansion": False, "fused_tile": 512, "native_polar_gather": False}


def _primitives(jaxpr) -> set[str]:
    out = set()

    def walk(j):
        for eqn in j.eqns:
            out.add(eqn.primitive.name)
            for value in eqn.params.values():
                for sub in value if isinstance(value, (list, tuple)) else [value]:
                    inner = getattr(sub, "jaxpr", sub)
                    if hasattr(inner, "eqns"):
                        walk(inner)

    walk(jaxpr.jaxpr)
    return out


def _abstract(**overrides):
    config = models.get_config("tiny", **TWO_STAGES, **overrides)
    model = nnx.eval_shape(lambda: models.DarSwinUnet(config, rngs=nnx.Rngs(params=0, dropout=1)))
    model.train()
    return model, config


def _inputs(batch=2):
    return (
        jax.ShapeDtypeStruct((batch, 64, 64, 3), jnp.float32),
        jax.ShapeDtypeStruct((batch,), jnp.float32),
        jax.ShapeDtypeStruct((batch, 4096, 4), jnp.int32),
    )


def _grad_primitives(model) -> set[str]:
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)

    def loss(p, r, image, xi, table):
        return jnp.sum(nnx.merge(graphdef, p, r, copy=True)(image, xi, table))

    return _primitives(jax.make_jaxpr(jax.grad(loss))(params, rest, *_inputs()))


def test_cpu_choices_are_the_measured_ones_and_none_takes_them():
    assert backend.DEFAULTS["cpu"] == {
        "hand_vjp": True, "remat": (0,), "fused_expansion": True, "fused_tile": 2048, "native_polar_gather": True,
    }  # fmt: skip
    assert set(backend.DEFAULTS["gpu"]) == set(backend.DEFAULTS["cpu"])
    config = models.get_config("paper")
    assert all(getattr(config, name) is None for name in backend.MODEL_FIELDS)
    with backend.use("cpu"):
        assert [config.speed_option(n) for n in backend.MODEL_FIELDS] == [True, (0,), True, 2048]
        assert [config.remat_stage(i) for i in range(4)] == [True, False, False, False]
    explicit = models.get_config("paper", hand_vjp=False, remat=True, fused_expansion=False, fused_tile=64)
    with backend.use("gpu"):
        assert [explicit.speed_option(n) for n in backend.MODEL_FIELDS] == [False, True, False, 64]
    with pytest.raises(ValueError, match="not a speed field"):
        config.speed_option("embed_dim")


def test_platform_resolution():
    assert backend.normalise("cuda") == backend.normalise("rocm") == backend.normalise("GPU") == "gpu"
    assert backend.platform() == backend.normalise(jax.default_backend())
    with jax.default_device(jax.devices("cpu")[0]):
        assert backend.platform() == "cpu"
        with backend.use("cuda"):
            assert backend.platform() == "gpu"
            with backend.use("tpu"):
                assert backend.platform() == "tpu"
            with backend.use(None):
                assert backend.platform() == "gpu"
        assert backend.platform() == "cpu"
    assert backend.mesh_platform(data_mesh(jax.devices("cpu"))) == "cpu"


def test_choice_errors_and_the_fallback_entry(monkeypatch):
    assert backend.choice("hand_vjp", "tpu") == backend.DEFAULTS["gpu"]["hand_vjp"]
    with pytest.raises(KeyError, match="no 'remat_everything'"):
        backend.choice("remat_everything", "cpu")
    monkeypatch.setitem(backend.DEFAULTS, "gpu", {**backend.DEFAULTS["gpu"], "native_polar_gather": True})
    with pytest.raises(ValueError, match="XLA:CPU only"):
        backend.choice("native_polar_gather", "gpu")


@pytest.mark.slow
def test_a_model_is_traced_with_the_choices_of_its_platform(monkeypatch):
    monkeypatch.setitem(backend.DEFAULTS, "gpu", dict(PLAIN))
    model, _ = _abstract()
    with backend.use("cpu"):
        cpu = _grad_primitives(model)
    with backend.use("gpu"):
        gpu = _grad_primitives(model)
    assert {"custom_vjp_call", "remat2"} <= cpu
    assert not {"custom_vjp_call", "remat2"} & gpu
    explicit, _ = _abstract(hand_vjp=True, remat=True)
    with backend.use("gpu"):
        assert {"custom_vjp_call", "remat2"} <= _grad_primitives(explicit)


@pytest.mark.slow
def test_the_step_and_the_prediction_trace_for_their_mesh(monkeypatch):
    """Traced under another platform's context, the Trainer's step and the Predictor's forward still take the
    choices of the platform of their mesh (here the CPU's)."""
    monkeypatch.setitem(backend.DEFAULTS, "gpu", dict(PLAIN))
    model, config = _abstract()
    mesh = data_mesh(jax.devices("cpu")[:1])
    model.eval()
    eval_graphdef = nnx.split(model, nnx.Param, ...)[0]
    model.train()
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    spec = ModelSpec(graphdef, eval_graphdef, "darswin-unet", config, mesh)
    image, xi, _ = _inputs()
    batch = {"image": image, "xi": xi, "depth": jax.ShapeDtypeStruct((2, 64, 64), jnp.float32),
             "mask": jax.ShapeDtypeStruct((2, 64, 64), jnp.bool_)}  # fmt: skip
    step = StepSpec(spec, 10, 1e-3, "adamw")
    opt_state = jax.eval_shape(step.optimizer().init, params)
    with backend.use("gpu"):
        predicted = _primitives(jax.make_jaxpr(functools.partial(_predict, spec=spec))(params, rest, image, xi))
        stepped = _primitives(jax.make_jaxpr(functools.partial(_train_step, spec=step))(params, rest, opt_state, batch))
    assert "custom_vjp_call" in predicted
    assert {"custom_vjp_call", "remat2"} <= stepped


def test_native_gather_follows_the_cpu_entry(monkeypatch):
    """DARSWIN_NATIVE=1 asks for the kernel; with the CPU entry's native_polar_gather off, impl="auto" is the XLA
    gather (no platform switch is traced, nothing is built)."""
    monkeypatch.setenv("DARSWIN_NATIVE", "1")
    monkeypatch.setitem(backend.DEFAULTS, "cpu", {**backend.DEFAULTS["cpu"], "native_polar_gather": False})
    image = np.zeros((64, 64, 3), np.float32)
    prims = _primitives(jax.make_jaxpr(lambda im: sampling.sample_polar(im, 0.5, impl="auto"))(image))
    assert "platform_index" not in prims
    np.testing.assert_array_equal(
        sampling.sample_polar(image + 1, 0.5, impl="auto"), sampling.sample_polar(image + 1, 0.5, impl="xla")
    )
