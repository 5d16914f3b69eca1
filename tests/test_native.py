"""The compiled CPU kernel of sample_polar (darswin_jax.native): every ISA variant against scipy, against the XLA
gather (values, vmap, derivatives), its build cache, the opt-in (never built unless asked) and the errors when it is
asked for but cannot be built."""

import functools
import os
import uuid
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from darswin_jax import native, sampling

# Variant name → extra compiler flags, and the CPU flag it needs.
VARIANTS = {
    "avx512": (("-march=native",), "avx512f"),
    "avx2": (("-march=native", "-mno-avx512f"), "avx2"),
    "scalar": (("-march=native", "-mno-avx512f", "-mno-avx2"), None),
}


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            return {word for line in f if line.startswith("flags") for word in line.split(":", 1)[1].split()}
    except OSError:
        return set()


def _require_kernel():
    status = native.status()
    if not status.ok:
        pytest.skip(f"native kernel not available here: {status.reason}")


@pytest.fixture(scope="module")
def variant_targets(tmp_path_factory):
    """Each ISA variant this CPU can run, built into a private directory and registered under its own name."""
    if native._compiler() is None:
        pytest.skip("no C++ compiler")
    flags = _cpu_flags()
    out, targets = tmp_path_factory.mktemp("native"), {}
    for name, (extra, needs) in VARIANTS.items():
        if needs is not None and needs not in flags:
            continue
        lib, isa = native.load(native.build(flags=extra, out_dir=out))
        assert isa == name
        target = f"darswin_test_{name}_{uuid.uuid4().hex[:8]}"
        native.register(lib, target)
        targets[name] = target
    return targets


def _scipy_polar(image, radii, cos, sin, centre, scale):
    """Independent reference: scipy's order-1 spline, zero outside, at the kernel's coordinates (float64)."""
    ndimage = pytest.importorskip("scipy.ndimage")
    r = radii.astype(np.float64)[:, None]
    rows = (centre + r * cos.astype(np.float64) * scale).ravel()
    cols = (centre + r * sin.astype(np.float64) * scale).ravel()
    out = [
        ndimage.map_coordinates(image[..., c].astype(np.float64), [rows, cols], order=1, mode="grid-constant", cval=0)
        for c in range(image.shape[-1])
    ]
    return np.stack(out, -1).reshape(len(radii), len(cos), image.shape[-1])


@pytest.mark.slow
@pytest.mark.parametrize("variant", sorted(VARIANTS))
@pytest.mark.parametrize("size, channels, num_az", [(64, 3, 256), (64, 1, 37), (9, 5, 21), (16, 4, 16)])
def test_variant_matches_scipy(variant_targets, variant, size, channels, num_az):
    if variant not in variant_targets:
        pytest.skip(f"this CPU cannot run the {variant} variant")
    rng = np.random.default_rng(size * 100 + channels + num_az)
    image = rng.uniform(-1, 1, (size, size, channels)).astype(np.float32)
    half = (size - 1) / 2
    # Radii inside, on the border (±S/2 px lands on the border pixel centres), just and far outside, negative.
    radii = np.concatenate(
        [rng.uniform(-1.3, 1.3, 40) * size / 2, np.array([0, size / 2, -size / 2, size / 2 + 1, 1e9, -1e9])]
    ).astype(np.float32)
    phi = 2 * np.pi * np.arange(num_az) / num_az
    cos, sin = np.cos(phi).astype(np.float32), np.sin(phi).astype(np.float32)
    cos[0], sin[0] = 1.0, 0.0  # exact axes: coordinates exactly on pixel centres and borders
    out = native.polar_bilinear(
        image, radii, cos, sin, centre=half, scale=half / (size / 2), target=variant_targets[variant]
    )
    assert out.shape == (len(radii), num_az, channels) and out.dtype == jnp.float32
    want = _scipy_polar(image, radii, cos, sin, half, half / (size / 2))
    # float32 coordinates round to ~4e-6 px; the image's slope is at most 2 per px.
    np.testing.assert_allclose(np.asarray(out), want, rtol=0, atol=2e-5)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
@pytest.mark.slow
def test_variant_batched(variant_targets, variant):
    """Leading batch dimensions (vmap's, nested) index image and radii together."""
    if variant not in variant_targets:
        pytest.skip(f"this CPU cannot run the {variant} variant")
    rng = np.random.default_rng(7)
    images = rng.uniform(size=(2, 3, 8, 8, 3)).astype(np.float32)
    radii = rng.uniform(-5, 5, (2, 3, 11)).astype(np.float32)
    cos, sin = np.cos(np.arange(19.0)).astype(np.float32), np.sin(np.arange(19.0)).astype(np.float32)
    call = jax.jit(
        lambda im, r: native.polar_bilinear(im, r, cos, sin, centre=3.5, scale=0.875, target=variant_targets[variant])
    )
    batched = np.asarray(call(images, radii))
    vmapped = np.asarray(jax.vmap(jax.vmap(call))(images, radii))
    for i in range(2):
        for j in range(3):
            one = np.asarray(call(images[i, j], radii[i, j]))
            np.testing.assert_array_equal(batched[i, j], one)
            np.testing.assert_array_equal(vmapped[i, j], one)


@pytest.mark.slow
def test_kernel_rejects_mismatched_batch():
    _require_kernel()
    with pytest.raises(ValueError, match="same batch dimensions"):
        native.polar_bilinear(np.zeros((2, 8, 8, 3)), np.zeros((3, 5)), np.ones(4), np.zeros(4), centre=3.5, scale=1.0)
    with pytest.raises(ValueError, match="one length"):
        native.polar_bilinear(np.zeros((8, 8, 3)), np.zeros(5), np.ones(4), np.zeros(3), centre=3.5, scale=1.0)


def _both(fn):
    return fn("xla"), fn("native")


@pytest.mark.slow
def test_sample_polar_native_matches_xla(monkeypatch):
    _require_kernel()
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.uniform(size=(2, 64, 64, 3)).astype(np.float32))
    xis = jnp.asarray([[0.0, 0.5, 1.0], [0.05, 0.3, 0.9]], jnp.float32)

    def nested(impl):
        one = lambda im, x: sampling.sample_polar(im, x, impl=impl)  # noqa: E731
        return jax.jit(jax.vmap(jax.vmap(one, (None, 0))))(images, xis)

    a, b = _both(nested)
    assert a.shape == b.shape == (2, 3, 400, 256, 3)
    # The two round the sample coordinates differently (XLA may or may not contract r·cos·s + c into an FMA).
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=2e-5)
    # "auto" is the XLA gather by default and the kernel when DARSWIN_NATIVE=1 asks for it (read at trace time).
    monkeypatch.delenv("DARSWIN_NATIVE", raising=False)
    auto = jax.jit(jax.vmap(sampling.sample_polar))(images, xis[:, 0])
    xla = jax.jit(jax.vmap(functools.partial(sampling.sample_polar, impl="xla")))(images, xis[:, 0])
    np.testing.assert_array_equal(np.asarray(auto), np.asarray(xla))
    monkeypatch.setenv("DARSWIN_NATIVE", "1")
    auto = jax.jit(jax.vmap(sampling.sample_polar))(images, xis[:, 0])
    kernel = jax.vmap(functools.partial(sampling.sample_polar, impl="native"))(images, xis[:, 0])
    np.testing.assert_array_equal(np.asarray(auto), np.asarray(kernel))
    np.testing.assert_allclose(np.asarray(auto), np.asarray(a[:, 0]), rtol=0, atol=2e-5)
    # Other grid shapes and channel counts, unjitted.
    image = jnp.asarray(rng.normal(size=(32, 32, 5)).astype(np.float32))
    opts = dict(radius_cuts=7, azimuth_cuts=5, samples_per_patch=(3, 3))
    a, b = _both(lambda impl: sampling.sample_polar(image, 0.7, impl=impl, **opts))
    assert b.shape == (21, 15, 5)
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-4)


@pytest.mark.slow
def test_sample_polar_native_derivatives(monkeypatch):
    """The kernel's derivatives are the XLA gather's: gradients in the image and in ξ, and forward mode."""
    _require_kernel()
    monkeypatch.setenv("DARSWIN_NATIVE", "1")  # so that "auto" takes the kernel too
    rng = np.random.default_rng(1)
    image = jnp.asarray(rng.uniform(size=(64, 64, 3)).astype(np.float32))

    def loss(impl, argnums):
        f = lambda im, x: jnp.sum(jnp.sin(3 * sampling.sample_polar(im, x, impl=impl)))  # noqa: E731
        return jax.jit(jax.grad(f, argnums=argnums))(image, jnp.float32(0.3))

    gi_x, gx_x = loss("xla", (0, 1))
    for impl in ("native", "auto"):  # auto: through lax.platform_dependent
        gi_n, gx_n = loss(impl, (0, 1))
        np.testing.assert_allclose(np.asarray(gi_n), np.asarray(gi_x), rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(float(gx_n), float(gx_x), rtol=1e-4)
    tangent = jnp.asarray(rng.normal(size=image.shape).astype(np.float32))
    (pa, ta), (pb, tb) = _both(
        lambda impl: jax.jvp(lambda im: sampling.sample_polar(im, 0.3, impl=impl), (image,), (tangent,))
    )
    np.testing.assert_allclose(np.asarray(pb), np.asarray(pa), rtol=0, atol=2e-5)
    np.testing.assert_array_equal(np.asarray(tb), np.asarray(ta))


def test_nan_lens_gives_nan():
    """A traced NaN ξ (no concrete check possible) gives NaN samples on both paths, never plausible zeros."""
    _require_kernel()
    image = jnp.ones((64, 64, 3), jnp.float32)
    for impl in ("xla", "native"):
        out = jax.jit(lambda x, impl=impl: sampling.sample_polar(image, x, impl=impl))(jnp.float32(jnp.nan))
        assert bool(jnp.isnan(out).all()), impl


def test_input_validation():
    image = np.zeros((64, 64, 3), np.float32)
    with pytest.raises(ValueError, match="impl must be one of"):
        sampling.sample_polar(image, 0.5, impl="cuda")
    for impl in ("xla", "auto"):  # an integer image is an error on every path, not a silent cast
        with pytest.raises(ValueError, match="floating-point"):
            sampling.sample_polar(np.zeros((64, 64, 3), np.int32), 0.5, impl=impl)


@pytest.mark.slow
def test_build_cache_reuses_library(tmp_path, capsys):
    if native._compiler() is None:
        pytest.skip("no C++ compiler")
    first = native.build(out_dir=tmp_path)
    assert "compiling the CPU polar gather kernel" in capsys.readouterr().err
    stamp = first.stat().st_mtime_ns
    assert native.build(out_dir=tmp_path) == first and first.stat().st_mtime_ns == stamp
    assert capsys.readouterr().err == ""  # a cache hit compiles nothing and says nothing
    assert [p.name for p in tmp_path.iterdir()] == [first.name]  # no partial files left behind


def test_build_errors_are_clear(tmp_path, monkeypatch):
    if Path("/bin/false").exists():  # a "compiler" that fails
        with pytest.raises(RuntimeError, match="compiling polar_bilinear.cc failed"):
            native.build(compiler="/bin/false", out_dir=tmp_path)
        assert list(tmp_path.iterdir()) == []
    with pytest.raises(RuntimeError, match="not found"):
        native.build(compiler="no-such-compiler-x9", out_dir=tmp_path)
    monkeypatch.setattr(native, "_compiler", lambda: None)
    with pytest.raises(RuntimeError, match="no C\\+\\+ compiler"):
        native.build(out_dir=tmp_path)


@pytest.fixture
def fresh_status(monkeypatch):
    """Run native's first-use initialisation again, then restore the session's state."""
    monkeypatch.setattr(native, "_status", None)
    yield
    monkeypatch.setattr(native, "_status", None)


def _broken_build(**_):
    raise RuntimeError("no C++ compiler found")


@pytest.mark.slow
@pytest.mark.parametrize("value", [None, "", "0", "off"])
def test_default_never_builds_the_kernel(fresh_status, monkeypatch, value):
    """Without DARSWIN_NATIVE=1, "auto" is the XLA gather and an ordinary call compiles or loads nothing."""
    if value is None:
        monkeypatch.delenv("DARSWIN_NATIVE", raising=False)
    else:
        monkeypatch.setenv("DARSWIN_NATIVE", value)
    monkeypatch.setattr(native, "build", lambda **_: pytest.fail("built the kernel without being asked"))
    monkeypatch.setattr(native, "load", lambda *_: pytest.fail("loaded the kernel without being asked"))
    assert not native.requested()
    image = np.random.default_rng(2).uniform(size=(64, 64, 3)).astype(np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plain = sampling.sample_polar(image, 0.5)
        jitted = jax.jit(jax.vmap(sampling.sample_polar))(image[None], jnp.asarray([0.5], jnp.float32))[0]
        grad = jax.grad(lambda im: jnp.sum(sampling.sample_polar(im, 0.5) ** 2))(jnp.asarray(image))
    xla = sampling.sample_polar(image, 0.5, impl="xla")
    np.testing.assert_array_equal(np.asarray(plain), np.asarray(xla))
    jitted_xla = jax.jit(lambda im: sampling.sample_polar(im, 0.5, impl="xla"))(image)
    np.testing.assert_array_equal(np.asarray(jitted), np.asarray(jitted_xla))
    assert grad.shape == image.shape
    assert native._status is None  # never initialised


def test_asked_for_but_unavailable_raises(fresh_status, monkeypatch):
    """impl="native" or DARSWIN_NATIVE=1 with a kernel that cannot be built: a clear error, never a silent fallback."""
    monkeypatch.setattr(native, "build", _broken_build)
    monkeypatch.setenv("DARSWIN_NATIVE", "1")
    image = np.zeros((64, 64, 3), np.float32)
    with pytest.raises(RuntimeError, match="DARSWIN_NATIVE=1 asks for the native polar gather.*compiler"):
        sampling.sample_polar(image, 0.5)
    with pytest.raises(RuntimeError, match="not available: no C\\+\\+ compiler"):
        sampling.sample_polar(image, 0.5, impl="native")
    status = native.status()
    assert not status.ok and "compiler" in status.reason
    # The XLA gather stays available on request, and "auto" is it again once the variable is gone.
    monkeypatch.delenv("DARSWIN_NATIVE")
    np.testing.assert_array_equal(
        np.asarray(sampling.sample_polar(image, 0.5)), np.asarray(sampling.sample_polar(image, 0.5, impl="xla"))
    )


def test_environment_values(monkeypatch):
    for value in ("1", "on", "true", "YES"):
        monkeypatch.setenv("DARSWIN_NATIVE", value)
        assert native.requested(), value
    for value in ("", "0", "off", "false", "no"):
        monkeypatch.setenv("DARSWIN_NATIVE", value)
        assert not native.requested(), value
    monkeypatch.setenv("DARSWIN_NATIVE", "maybe")
    with pytest.raises(ValueError, match="DARSWIN_NATIVE must be"):
        native.requested()
    with pytest.raises(ValueError, match="DARSWIN_NATIVE must be"):
        sampling.sample_polar(np.zeros((64, 64, 3), np.float32), 0.5)


def test_default_cache_location(monkeypatch, tmp_path):
    monkeypatch.setenv("DARSWIN_CACHE", str(tmp_path))
    assert native._cache_dir() == tmp_path / "native"
    monkeypatch.delenv("DARSWIN_CACHE")
    assert native._cache_dir() == Path.home() / ".cache" / "darswin_jax" / "native"
    assert os.path.isfile(native.SOURCE)


SHARDED = """
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P
from darswin_jax import sampling
mesh = jax.make_mesh((2,), ("data",))
put = lambda x: jax.device_put(x, NamedSharding(mesh, P("data")))
images = put(jnp.asarray(np.random.default_rng(0).uniform(size=(4, 64, 64, 3)).astype(np.float32)))
xis = put(jnp.linspace(0, 1, 4, dtype=jnp.float32))
auto = jax.jit(jax.vmap(sampling.sample_polar))(images, xis)
xla = jax.jit(jax.vmap(lambda i, x: sampling.sample_polar(i, x, impl="xla")))(images, xis)
assert auto.sharding.spec == xla.sharding.spec == P("data", None, None, None), (auto.sharding, xla.sharding)
np.testing.assert_array_equal(np.asarray(auto), np.asarray(xla))
print("ok")
"""


@pytest.mark.slow
def test_auto_keeps_a_sharded_gather_sharded():
    """With several CPU devices "auto" is the XLA gather even with DARSWIN_NATIVE=1: it stays sharded (the kernel
    would be replicated)."""
    import subprocess
    import sys

    flags = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    env = dict(os.environ, XLA_FLAGS=flags, PYTHONPATH=str(native.SOURCE.parents[2]), DARSWIN_NATIVE="1")
    result = subprocess.run([sys.executable, "-c", SHARDED], env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr[-3000:]
