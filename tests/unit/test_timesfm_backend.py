"""The ``timesfm`` backend on the real TimesFM 2.5 module class.

A small configuration of ``TimesFM_2p5_200M_torch_module`` (2 layers, width 128, 3.2 M
parameters) with seeded random weights is saved as safetensors and loaded back through the
loader users use (:class:`TimesFMForecaster` with a checkpoint path). Random weights make
these tests about the wrapper (shapes, batching, padding, normalisation, loading), never about
forecast accuracy.

Tolerances: the model runs in float32. Batched and per-series forecasts differ only by float32
round-off in differently blocked matrix products; they must agree to ``rtol = 1e-4`` with
``atol = 1e-4`` times the spread of the contexts (measured: 2e-6 absolute on values of order 1).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest
import torch
from fmguard.forecasters import ForecasterError, make_forecaster
from fmguard.forecasters.ar import ARForecaster
from fmguard.forecasters.timesfm_backend import (
    ENV_CHECKPOINT,
    FULL_SIZE,
    N_QUANTILES,
    SMALL_SIZE,
    CheckpointError,
    TimesFMForecaster,
    inspect_checkpoint,
    round_up,
    save_random_checkpoint,
)
from safetensors.torch import save_file

RTOL = 1e-4
ATOL_REL = 1e-4


@pytest.fixture(scope="module")
def ckpt_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("timesfm_small")
    save_random_checkpoint(d, SMALL_SIZE, seed=3)
    return d


@pytest.fixture(scope="module")
def fc(ckpt_dir):
    return TimesFMForecaster(ckpt_dir, max_context=100, device="cpu")


def series(n_series: int, lengths, seed: int = 0, offset: float = 0.0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    if isinstance(lengths, int):
        lengths = [lengths] * n_series
    return [
        offset + np.sin(0.2 * (i + 1) * np.arange(n)) + 0.1 * rng.standard_normal(n)
        for i, n in zip(range(n_series), lengths, strict=True)
    ]


def close(a, b, scale=1.0):
    np.testing.assert_allclose(a, b, rtol=RTOL, atol=ATOL_REL * scale)


def test_definition_sizes_match_the_module_class():
    from timesfm.timesfm_2p5.timesfm_2p5_base import TimesFM_2p5_200M_Definition
    from timesfm.timesfm_2p5.timesfm_2p5_torch import TimesFM_2p5_200M_torch_module

    assert FULL_SIZE.definition() == TimesFM_2p5_200M_Definition()
    with torch.device("meta"):  # shapes only, no memory
        full = TimesFM_2p5_200M_torch_module()
        small = TimesFM_2p5_200M_torch_module.__new__(TimesFM_2p5_200M_torch_module)
        object.__setattr__(small, "config", SMALL_SIZE.definition())
        small.__init__()
    assert sum(p.numel() for p in full.parameters()) == 231_289_280
    assert sum(p.numel() for p in small.parameters()) == 3_212_864
    assert type(small) is TimesFM_2p5_200M_torch_module
    # the package's class attribute is untouched
    assert TimesFM_2p5_200M_torch_module.config == TimesFM_2p5_200M_Definition()


def test_shapes_dtypes_and_labels(fc, ckpt_dir):
    ctx = series(5, 100)
    out = fc.forecast(ctx)
    assert out.point.shape == (5, 1) and out.point.dtype == np.float64
    assert out.quantiles.shape == (5, 1, N_QUANTILES) and out.quantiles.dtype == np.float64
    np.testing.assert_array_equal(out.point, out.quantiles[:, :, 5])  # point = median
    assert np.isfinite(out.quantiles).all()
    out3 = fc.forecast(ctx, horizon=3)
    assert out3.point.shape == (5, 3) and out3.quantiles.shape == (5, 3, N_QUANTILES)
    # horizon 1 of a horizon-3 call is the one-step forecast
    close(out3.point[:, 0], out.point[:, 0])
    d = fc.describe()
    assert d["name"] == "timesfm" and d["weights"] == "random" and d["random_seed"] == 3
    assert d["parameters"] == 3_212_864 and d["compiled_max_context"] == 128
    assert d["size"] == {"num_layers": 2, "model_dims": 128, "hidden_dims": 128, "num_heads": 4}


def test_does_not_mutate_inputs(fc):
    ctx = series(3, [100, 40, 7])  # float64 arrays: the base class passes them through as-is
    before = [c.copy() for c in ctx]
    ids = [id(c) for c in ctx]
    fc.forecast(ctx)
    # a fixed batch of 2 fills its last chunk up; the package itself is never given ctx
    TimesFMForecaster(model=fc.model, max_context=100, batch_size=2, device="cpu").forecast(ctx)
    assert len(ctx) == 3 and [id(c) for c in ctx] == ids
    for a, b in zip(ctx, before, strict=True):
        np.testing.assert_array_equal(a, b)


def test_batched_equals_per_series_with_different_lengths(fc):
    lengths = [100, 97, 64, 33, 32, 20, 5, 100, 150, 250]  # 150 and 250 are truncated to 100
    ctx = series(len(lengths), lengths, seed=1)
    batched = fc.forecast(ctx).quantiles
    single = np.concatenate([fc.forecast([c]).quantiles for c in ctx])
    close(batched, single)
    # fixed chunks of 4 (the last one padded by the package) give the same forecasts
    chunked = TimesFMForecaster(model=fc.model, max_context=100, batch_size=4, device="cpu")
    close(chunked.forecast(ctx).quantiles, batched)


def test_matches_the_package_forecast(fc):
    """Independent path: the package's own forecast() on the same padded inputs."""
    from timesfm import ForecastConfig

    ctx = series(7, [100, 90, 64, 100, 12, 100, 130], seed=9)
    raw = TimesFMForecaster(
        model=fc.model, max_context=100, normalize_inputs=False, infer_is_positive=False
    )
    ours = raw.forecast(ctx, horizon=2).quantiles
    cfg = ForecastConfig(128, 128, per_core_batch_size=7, force_flip_invariance=False)
    fc.model.compile(dataclasses.replace(cfg, infer_is_positive=False))
    _, theirs = fc.model.forecast(horizon=2, inputs=list(ctx))
    np.testing.assert_allclose(ours, theirs, rtol=1e-6, atol=1e-6)


def test_long_contexts_keep_their_last_max_context_values(fc):
    (long,) = series(1, 300, seed=2)
    close(fc.forecast([long]).point, fc.forecast([long[-128:]]).point)


def test_padding_is_masked(fc):
    """max_context 128 (fmguard: L rounded up) and 512 (the authors') give the same forecast."""
    ctx = series(4, [100, 60, 31, 100], seed=4)
    wide = TimesFMForecaster(model=fc.model, max_context=512, device="cpu")
    close(wide.forecast(ctx).quantiles, fc.forecast(ctx).quantiles)


def test_max_context_none_follows_the_longest_context(fc):
    lazy = TimesFMForecaster(model=fc.model, device="cpu")
    lazy.forecast(series(2, 40))
    assert lazy.describe()["compiled_max_context"] == 64
    lazy.forecast(series(2, 100))
    assert lazy.describe()["compiled_max_context"] == 128
    lazy.forecast(series(2, 40))  # never shrinks
    assert lazy.describe()["compiled_max_context"] == 128
    assert round_up(100) == 128 and round_up(128) == 128 and round_up(1) == 32


def test_normalisation_ignores_padding(fc):
    """Float64 z-scoring of the real values: forecasts shift with the data to round-off.

    Contexts of 100 values of spread ~0.7 around 1000, padded to 128. The package's own
    ``normalize_inputs`` casts to float32 first and counts the zero padding in its mean and
    standard deviation; its shifted forecasts move by orders of magnitude more.
    """
    from timesfm import ForecastConfig

    nopos = TimesFMForecaster(model=fc.model, max_context=100, infer_is_positive=False)
    ctx = series(6, [100, 100, 70, 50, 100, 90], seed=5)
    scale = float(np.std(np.concatenate(ctx)))
    base = nopos.forecast(ctx).point
    shifted = nopos.forecast([c + 1000.0 for c in ctx]).point - 1000.0
    ours = np.max(np.abs(shifted - base))
    assert ours < 1e-7 * scale
    m = fc.model
    cfg = ForecastConfig(128, 128, normalize_inputs=True, per_core_batch_size=6)
    m.compile(dataclasses.replace(cfg, force_flip_invariance=False, infer_is_positive=False))
    pkg_base, _ = m.forecast(horizon=1, inputs=list(ctx))
    pkg_shifted, _ = m.forecast(horizon=1, inputs=[c + 1000.0 for c in ctx])
    pkg = np.max(np.abs(pkg_shifted - 1000.0 - pkg_base))
    assert pkg > 100 * max(ours, 1e-12 * scale)
    # the forecaster notices another user compiled the shared model and recompiles
    np.testing.assert_allclose(nopos.forecast(ctx).point, base, rtol=1e-12)


def test_flip_invariance_option(fc):
    ctx = series(4, [100, 80, 50, 100], seed=6)
    neg = [-c for c in ctx]
    flip = TimesFMForecaster(model=fc.model, max_context=100, flip_invariance=True)
    assert np.max(np.abs(flip.forecast(neg).point + flip.forecast(ctx).point)) < 1e-5
    # without it, a model with random weights is far from odd
    plain = TimesFMForecaster(model=fc.model, max_context=100, infer_is_positive=False)
    assert np.max(np.abs(plain.forecast(neg).point + plain.forecast(ctx).point)) > 1e-2


def test_infer_is_positive_clamps_nonnegative_contexts(fc):
    ctx = [np.abs(c) * 0.01 for c in series(8, 100, seed=7)]
    clamped = fc.forecast(ctx).quantiles
    free = TimesFMForecaster(model=fc.model, max_context=100, infer_is_positive=False)
    raw = free.forecast(ctx).quantiles
    assert clamped.min() >= 0.0
    np.testing.assert_allclose(clamped, np.maximum(raw, 0.0), rtol=1e-12)


def test_constant_and_tiny_contexts_are_finite(fc):
    out = fc.forecast([np.full(100, 3.5), np.array([2.0]), np.zeros(10)])
    assert np.isfinite(out.quantiles).all()


def test_load_from_directory_and_from_file(ckpt_dir, tmp_path):
    file = save_random_checkpoint(tmp_path / "small.safetensors", SMALL_SIZE, seed=3)
    assert file.name == "small.safetensors"
    assert inspect_checkpoint(file)[0] == SMALL_SIZE
    ctx = series(3, 100, seed=8)
    a = TimesFMForecaster(ckpt_dir, max_context=100, device="cpu")
    b = TimesFMForecaster(file, max_context=100, device="cpu")
    c = TimesFMForecaster(ckpt_dir / "model.safetensors", max_context=100, device="cpu")
    np.testing.assert_array_equal(a.forecast(ctx).quantiles, b.forecast(ctx).quantiles)
    np.testing.assert_array_equal(a.forecast(ctx).quantiles, c.forecast(ctx).quantiles)
    # another seed is another model
    other = save_random_checkpoint(tmp_path / "other", SMALL_SIZE, seed=4)
    d = TimesFMForecaster(other.parent, max_context=100, device="cpu")
    assert np.max(np.abs(d.forecast(ctx).point - a.forecast(ctx).point)) > 1e-3


def test_checkpoint_errors(tmp_path, ckpt_dir):
    with pytest.raises(CheckpointError, match="not found"):
        TimesFMForecaster(tmp_path / "nowhere", device="cpu")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="holds no model.safetensors"):
        TimesFMForecaster(tmp_path / "empty", device="cpu")
    save_file({"x": torch.zeros(3)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(CheckpointError, match="not a TimesFM 2.5"):
        TimesFMForecaster(tmp_path / "other.safetensors", device="cpu")
    # a TimesFM file with one tensor missing fails the package's strict load
    from safetensors.torch import load_file

    state = load_file(str(ckpt_dir / "model.safetensors"))
    state.pop("output_projection_point.output_layer.weight")
    save_file(state, str(tmp_path / "broken.safetensors"))
    with pytest.raises(CheckpointError, match="could not load"):
        TimesFMForecaster(tmp_path / "broken.safetensors", device="cpu")
    (tmp_path / "junk.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(CheckpointError):
        TimesFMForecaster(tmp_path / "junk.safetensors", device="cpu")


def test_bad_input_and_options_raise(fc):
    with pytest.raises(ForecasterError, match="NaN"):
        fc.forecast([np.ones(50), np.array([1.0, np.nan, 2.0])])
    with pytest.raises(ForecasterError, match="1-D"):
        fc.forecast([np.ones((2, 50))])
    with pytest.raises(ForecasterError, match="needs >= 1"):
        fc.forecast([np.array([])])
    with pytest.raises(ForecasterError, match="horizon"):
        fc.forecast([np.ones(50)], horizon=0)
    for bad in ({"batch_size": 0}, {"max_context": 0}, {"horizon": 0}, {"device": "nodevice"}):
        with pytest.raises(ForecasterError):
            TimesFMForecaster(model=fc.model, **{"device": "cpu", **bad})
    assert fc.forecast([]).point.shape == (0, 1)
    # a horizon beyond the compiled 128 recompiles instead of failing
    assert fc.forecast([np.ones(50)], horizon=130).point.shape == (1, 130)


def test_factory_builds_timesfm(ckpt_dir):
    f = make_forecaster("timesfm", checkpoint=str(ckpt_dir), max_context=50, device="cpu")
    assert isinstance(f, TimesFMForecaster) and f.name == "timesfm"


def test_auto_falls_back_to_ar_with_a_warning(monkeypatch, caplog, tmp_path):
    monkeypatch.delenv(ENV_CHECKPOINT, raising=False)
    with caplog.at_level(logging.WARNING, logger="fmguard.forecasters"):
        f = make_forecaster("auto")
    assert isinstance(f, ARForecaster) and f.name == "ar"
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "no TimesFM checkpoint configured" in warnings[0].getMessage()
    assert f.describe()["selection"]["chosen"] == "ar"
    ctx = series(2, 60)
    assert f.forecast(ctx).point.shape == (2, 1)

    caplog.clear()
    monkeypatch.setenv(ENV_CHECKPOINT, str(tmp_path / "missing"))
    with caplog.at_level(logging.WARNING, logger="fmguard.forecasters"):
        f = make_forecaster("auto", ar_options={"order": 4})
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "missing" in warnings[0].getMessage()
    assert "did not load" in f.describe()["selection"]["reason"] and f.order == 4


def test_auto_picks_timesfm_when_the_checkpoint_loads(monkeypatch, caplog, ckpt_dir):
    monkeypatch.setenv(ENV_CHECKPOINT, str(ckpt_dir))
    with caplog.at_level(logging.WARNING, logger="fmguard.forecasters"):
        f = make_forecaster("auto", max_context=100, device="cpu")
    assert isinstance(f, TimesFMForecaster)
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    sel = f.describe()["selection"]
    assert sel["chosen"] == "timesfm" and ENV_CHECKPOINT in sel["reason"]


@pytest.mark.slow
def test_engine_batch_step_equals_per_stream_steps(fc):
    """step_batch (one TimesFM call per step for all channels of all streams, contexts of
    different lengths) forecasts what each stream's own call forecasts."""
    from fmguard.engine import DetectorConfig, Phase, StreamDetector, step_batch

    cfgs = [
        DetectorConfig(profile="paper", m=3, L=50, T_w=10, T_c=8),
        DetectorConfig(profile="paper", m=1, L=30, T_w=14, T_c=5),
    ]
    batched = [StreamDetector(c) for c in cfgs]
    alone = [StreamDetector(c) for c in cfgs]
    rng = np.random.default_rng(10)
    k = np.arange(40)[:, None]
    ys = [np.sin(0.3 * k + np.arange(3)) + 0.05 * rng.standard_normal((40, 3)),
          np.cos(0.2 * k) + 0.05 * rng.standard_normal((40, 1))]  # fmt: skip
    for t in range(40):
        steps = step_batch([(d, y[t]) for d, y in zip(batched, ys, strict=True)], fc)
        for d, y, s in zip(alone, ys, steps, strict=True):
            ref = d.step(y[t], fc)
            assert s.phase == ref.phase
            if ref.y_hat is not None:
                close(s.y_hat, ref.y_hat)
    assert [d.phase for d in batched] == [Phase.ONLINE, Phase.ONLINE]
