"""``timesfm``: TimesFM 2.5 (200M) through the official ``timesfm`` package.

The paper (Sec. II-C, Algorithm 1 line 4) uses TimesFM as a zero-shot one-step forecaster,
each channel an independent univariate series. This backend loads
``timesfm.TimesFM_2p5_200M_torch`` with the package's own loader and calls the package's own
``forecast``; what it adds is how it is called:

* **One forward pass per detection step.** The batch is padded and normalised here with
  vectorised numpy and handed to the package's compiled decode (``compiled_decode``, the
  function its ``forecast`` runs for each chunk of ``per_core_batch_size`` series) in one
  piece. The package's ``forecast`` prepares each series in a Python loop (125 ms for 3,400
  series on the 2-core CPU here, 6x the 20 ms budget of a 50 Hz step; the vectorised version
  takes 15 ms) and, with its default ``per_core_batch_size=1``, decodes the series of a call
  one at a time, which is how the authors' scripts ran. ``per_core_batch_size`` is still set
  to the batch: compiling is a cheap closure, redone when the batch size changes (counted in
  :meth:`TimesFMForecaster.describe`). A fixed ``batch_size`` runs chunks of that size
  instead, the last one filled up with copies of a row (fixed shapes for ``torch_compile``).
* **max_context = L rounded up to 32** (the patch length), not 512. Shorter contexts are
  left-padded and masked; padded patches are excluded from attention and from the model's
  running statistics, so the forecast is the same up to float32 round-off
  (``test_padding_is_masked``), but the transformer runs on 4 patches instead of 16 for
  L = 100. Longer contexts keep their last ``max_context`` values, as in the package.
* **Input normalisation ignores the padding.** The package's ``normalize_inputs`` casts the
  raw values to float32 and then takes ``mean``/``std`` over the whole left-padded row, zeros
  included (timesfm 3.0.2, ``timesfm_2p5_torch.py``, ``_compiled_decode``): 100 values around
  1000 with spread 0.01, padded to 128, give mu ~ 781 and sigma ~ 413, so the normalised
  signal is ~0.53 +- 2e-5 and float32 resolves only a few hundred levels of it. Here each
  context is z-scored in float64 over its real values only, the package gets
  ``normalize_inputs=False``, and the output is mapped back in float64: forecasts then follow
  an offset of 1000 to round-off, while the package's own path moves by orders of magnitude
  more (``test_normalisation_ignores_padding``). ``infer_is_positive`` (the package's clamp of
  forecasts at 0 when a context has no negative value) is applied here on the raw values too.
* **Flip invariance** (``force_flip_invariance``: forecast ``x`` and ``-x`` and average, so
  ``f(-x) = -f(x)``) costs a second forward pass, i.e. doubles the time per step; it is off
  by default here (the package's default is on, as in the authors' scripts).
* The caller's contexts are never mutated (the package's ``forecast`` extends the list it is
  given in place; it is not used on callers' data here).

Outputs are float64: ``point`` [N, H] is the median (the package's ``decode_index`` 5) and
``quantiles`` [N, H, 10] holds the mean at index 0 and the 10th..90th percentiles at 1..9.

Checkpoints: a directory holding ``model.safetensors``, a ``.safetensors`` file, or a model-hub
id such as ``google/timesfm-2.5-200m-pytorch`` (only where the hub is reachable). The layer
sizes are read from the file's tensor shapes, so smaller configurations of the same module
class (:data:`SMALL_SIZE`, 2 layers of width 128, 3.2 M parameters) load through the same path;
:func:`save_random_checkpoint` writes one with random weights for tests and benchmarks, marked
as random in the file's metadata and in :meth:`TimesFMForecaster.describe`. Numbers from random
weights are timings only, never TimesFM forecasting results.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .base import Forecast, Forecaster, ForecasterError

if TYPE_CHECKING:  # pragma: no cover
    from timesfm import TimesFM_2p5_200M_torch

log = logging.getLogger(__name__)

#: the official checkpoint on the model hub (Apache-2.0)
DEFAULT_REPO_ID = "google/timesfm-2.5-200m-pytorch"
#: environment variable naming a checkpoint (directory, file or hub id)
ENV_CHECKPOINT = "FMGUARD_TIMESFM_CHECKPOINT"
#: the file a checkpoint directory holds (the package's ``WEIGHTS_FILENAME``)
WEIGHTS_FILENAME = "model.safetensors"
#: input patch length: max_context is rounded up to a multiple of it
PATCH_LEN = 32
#: mean + 9 deciles
N_QUANTILES = 10
#: index of the median in the quantile axis (the package's ``decode_index``)
MEDIAN_INDEX = 5
#: safetensors metadata key marking weights written by :func:`save_random_checkpoint`
RANDOM_WEIGHTS_KEY = "fmguard_random_weights_seed"

_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


class CheckpointError(ValueError):
    """A TimesFM checkpoint could not be found or loaded (the message says which and why)."""


@dataclasses.dataclass(frozen=True)
class TimesFMSize:
    """The sizes of TimesFM 2.5 that can shrink without changing the module class.

    Patch lengths (32 in, 128 out), the 10 quantiles and the quantile horizon (1024) fix the
    tokenizer input (64) and the output widths (1280, 10240); the rest is free.
    """

    num_layers: int = 20
    model_dims: int = 1280
    hidden_dims: int = 1280
    num_heads: int = 16

    def definition(self) -> Any:
        """The package's ``TimesFM_2p5_200M_Definition`` with these sizes."""
        from timesfm.timesfm_2p5.timesfm_2p5_base import TimesFM_2p5_200M_Definition

        d = TimesFM_2p5_200M_Definition()
        if self == FULL_SIZE:
            return d
        md, hd = self.model_dims, self.hidden_dims
        xf = dataclasses.replace(
            d.stacked_transformers.transformer,
            model_dims=md,
            hidden_dims=hd,
            num_heads=self.num_heads,
        )
        return dataclasses.replace(
            d,
            tokenizer=dataclasses.replace(d.tokenizer, hidden_dims=hd, output_dims=md),
            stacked_transformers=dataclasses.replace(
                d.stacked_transformers, num_layers=self.num_layers, transformer=xf
            ),
            output_projection_point=dataclasses.replace(
                d.output_projection_point, input_dims=md, hidden_dims=hd
            ),
            output_projection_quantiles=dataclasses.replace(
                d.output_projection_quantiles, input_dims=md, hidden_dims=hd
            ),
        )


#: the published TimesFM 2.5 200M configuration (231,289,280 parameters)
FULL_SIZE = TimesFMSize()
#: a small configuration of the same module class for tests and CI (3.2 M parameters)
SMALL_SIZE = TimesFMSize(num_layers=2, model_dims=128, hidden_dims=128, num_heads=4)


def resolve_device(device: str = "auto") -> str:
    """``"auto"`` -> ``"cuda"`` when a CUDA device is visible, else ``"cpu"``."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ForecasterError(f"unknown torch device {device!r}") from exc
    return device


def build_model(
    size: TimesFMSize = FULL_SIZE, *, device: str = "cpu", torch_compile: bool = False
) -> TimesFM_2p5_200M_torch:
    """An unloaded ``TimesFM_2p5_200M_torch`` whose module has the layer sizes ``size``.

    The full size is the package's own constructor. A smaller size builds the same module
    class, ``TimesFM_2p5_200M_torch_module``, with its ``config`` (a class attribute the
    constructor reads) overridden on the instance before ``__init__`` runs, so no package
    class or global is changed.
    """
    from timesfm import TimesFM_2p5_200M_torch
    from timesfm.timesfm_2p5.timesfm_2p5_torch import TimesFM_2p5_200M_torch_module

    if size == FULL_SIZE:
        model = TimesFM_2p5_200M_torch(torch_compile=torch_compile)
    else:
        module = TimesFM_2p5_200M_torch_module.__new__(TimesFM_2p5_200M_torch_module)
        object.__setattr__(module, "config", size.definition())
        module.__init__()
        model = TimesFM_2p5_200M_torch.__new__(TimesFM_2p5_200M_torch, torch_compile=torch_compile)
        model.model = module
        model.torch_compile = torch_compile
    _place(model, device)
    return model


def _place(model: TimesFM_2p5_200M_torch, device: str) -> None:
    """Put the module on ``device``; one device per model, so the global batch = the batch."""
    import torch

    model.model.device = torch.device(device)
    model.model.device_count = 1
    model.model.to(model.model.device)


def count_parameters(model: TimesFM_2p5_200M_torch) -> int:
    return int(sum(p.numel() for p in model.model.parameters()))


def randomize_weights_(model: TimesFM_2p5_200M_torch, seed: int = 0) -> None:
    """Fill every parameter with seeded random values of a sensible scale (in place).

    Linear weights ~ N(0, 1/fan_in), biases ~ N(0, 0.02^2), RMS-norm scales ~ N(1, 0.1^2) and
    per-dimension attention scales ~ N(0, 0.1^2). The package initialises the norm scales to
    0, which would zero every attention and feed-forward branch and leave attention masking
    untested; the FLOPs are the same either way.
    """
    import torch

    g = torch.Generator(device="cpu").manual_seed(seed)
    with torch.no_grad():
        for name, p in model.model.named_parameters():
            if p.ndim == 2:
                r = torch.randn(p.shape, generator=g) / math.sqrt(p.shape[1])
            elif name.endswith("per_dim_scale"):
                r = 0.1 * torch.randn(p.shape, generator=g)
            elif name.endswith(".scale"):
                r = 1.0 + 0.1 * torch.randn(p.shape, generator=g)
            else:
                r = 0.02 * torch.randn(p.shape, generator=g)
            p.copy_(r.to(p.dtype))
    model.model.eval()


def random_model(
    size: TimesFMSize = FULL_SIZE, *, seed: int = 0, device: str = "cpu"
) -> TimesFM_2p5_200M_torch:
    """A ``TimesFM_2p5_200M_torch`` of ``size`` with random weights (timings only)."""
    model = build_model(size, device="cpu")
    randomize_weights_(model, seed)
    _place(model, device)
    return model


def save_random_checkpoint(
    path: str | Path, size: TimesFMSize = SMALL_SIZE, *, seed: int = 0
) -> Path:
    """Write random weights of ``size`` as safetensors; return the file written.

    ``path`` ending in ``.safetensors`` is the file; anything else is a directory that gets
    ``model.safetensors`` (the layout the package's loader expects). The file's metadata says
    the weights are random, and :class:`TimesFMForecaster` reports it.
    """
    from safetensors.torch import save_file

    path = Path(path)
    file = path if path.suffix == ".safetensors" else path / WEIGHTS_FILENAME
    file.parent.mkdir(parents=True, exist_ok=True)
    model = random_model(size, seed=seed)
    state = {k: v.contiguous() for k, v in model.model.state_dict().items()}
    save_file(state, str(file), metadata={"format": "pt", RANDOM_WEIGHTS_KEY: str(seed)})
    return file


def inspect_checkpoint(file: str | Path) -> tuple[TimesFMSize, dict[str, str]]:
    """Layer sizes (from tensor shapes) and metadata of a TimesFM 2.5 safetensors file."""
    from safetensors import safe_open

    try:
        with safe_open(str(file), framework="pt") as f:
            keys = set(f.keys())
            meta = dict(f.metadata() or {})

            def shape(key: str) -> list[int]:
                return list(f.get_slice(key).get_shape())

            layers = {int(m.group(1)) for k in keys if (m := re.match(r"stacked_xf\.(\d+)\.", k))}
            model_dims = shape("tokenizer.output_layer.weight")[0]
            hidden_dims = shape("stacked_xf.0.ff0.weight")[0]
            head_dim = shape("stacked_xf.0.attn.query_ln.scale")[0]
    except Exception as exc:  # noqa: BLE001 - any failure means "not a TimesFM 2.5 file"
        raise CheckpointError(f"{file} is not a TimesFM 2.5 safetensors checkpoint: {exc}") from exc
    if not layers or model_dims % head_dim:
        raise CheckpointError(f"{file} is not a TimesFM 2.5 checkpoint (no transformer layers)")
    size = TimesFMSize(
        num_layers=len(layers),
        model_dims=model_dims,
        hidden_dims=hidden_dims,
        num_heads=model_dims // head_dim,
    )
    return size, meta


def load_model(
    checkpoint: str | Path, *, device: str = "cpu", torch_compile: bool = False
) -> tuple[TimesFM_2p5_200M_torch, dict[str, Any]]:
    """Load TimesFM 2.5 from a directory, a ``.safetensors`` file or a model-hub id.

    Local checkpoints go through the package's ``load_checkpoint`` (strict: every tensor must
    match); hub ids through ``TimesFM_2p5_200M_torch.from_pretrained``. Returns the model and a
    description (source, sizes, parameter count, whether the weights are random).
    Raises :class:`CheckpointError` with the reason on any failure.
    """
    text = str(checkpoint)
    path = Path(text).expanduser()
    info: dict[str, Any] = {"checkpoint": text}
    if path.is_dir() or path.is_file():
        file = path / WEIGHTS_FILENAME if path.is_dir() else path
        if not file.is_file():
            raise CheckpointError(f"checkpoint directory {path} holds no {WEIGHTS_FILENAME}")
        size, meta = inspect_checkpoint(file)
        try:
            model = build_model(size, device=device, torch_compile=False)
            model.load_checkpoint(str(path), torch_compile=torch_compile)
        except Exception as exc:  # noqa: BLE001 - report any loader failure with its cause
            raise CheckpointError(f"could not load TimesFM checkpoint {path}: {exc}") from exc
        seed = meta.get(RANDOM_WEIGHTS_KEY)
        info["source"] = "file"
        info["weights"] = "random" if seed is not None else "checkpoint"
        if seed is not None:
            info["random_seed"] = int(seed)
    elif _HUB_ID.match(text) and not text.startswith((".", "~")):
        try:
            from timesfm import TimesFM_2p5_200M_torch

            model = TimesFM_2p5_200M_torch.from_pretrained(text, torch_compile=torch_compile)
        except Exception as exc:  # noqa: BLE001 - network, auth, missing repo ...
            raise CheckpointError(
                f"could not load TimesFM from the model hub id {text}: {exc}"
            ) from exc
        size = FULL_SIZE
        info["source"] = "hub"
        info["weights"] = "checkpoint"
    else:
        raise CheckpointError(
            f"TimesFM checkpoint {text!r} not found: give a directory holding "
            f"{WEIGHTS_FILENAME}, a .safetensors file, or a hub id like {DEFAULT_REPO_ID}"
        )
    _place(model, device)
    info["size"] = dataclasses.asdict(size)
    info["parameters"] = count_parameters(model)
    return model, info


def round_up(n: int, multiple: int = PATCH_LEN) -> int:
    """``n`` rounded up to a multiple of ``multiple`` (the package's own rounding)."""
    return int(math.ceil(n / multiple) * multiple)


class TimesFMForecaster(Forecaster):
    """TimesFM 2.5 as an fmguard forecaster (see the module docstring for what it changes).

    Parameters
    ----------
    checkpoint
        directory holding ``model.safetensors``, a ``.safetensors`` file, or a hub id; ``None``
        reads ``$FMGUARD_TIMESFM_CHECKPOINT`` and else tries :data:`DEFAULT_REPO_ID` (hub).
    max_context
        the context length ``L``, rounded up to a multiple of 32; longer contexts keep their
        last ``max_context`` values. ``None``: the longest context seen so far, rounded up
        (recompiles when a longer one arrives).
    horizon
        the largest horizon to compile for (the package rounds it up to 128; any horizon up to
        128 costs the same single forward pass).
    batch_size
        ``per_core_batch_size``. ``None`` (default): the size of each call, so every call is
        one batched forward pass (recompiled when it changes, microseconds). An int: calls run
        in chunks of that size, the last chunk filled up with copies of a row.
    flip_invariance
        forecast ``x`` and ``-x`` and average (``f(-x) = -f(x)``): two forward passes, twice
        the time per step. Default ``False``.
    normalize_inputs
        z-score each context over its real values in float64 before the model and undo it on
        the output (default ``True``); the package's own normalisation is never used because
        it counts the left padding.
    infer_is_positive
        clamp forecasts at 0 for contexts with no negative value (the package's default
        behaviour, default ``True``).
    device
        ``"auto"`` (CUDA if available, else CPU), ``"cpu"``, ``"cuda"``, ``"cuda:1"`` ...
    torch_compile
        wrap the module's forward in ``torch.compile`` when loading a checkpoint (the
        package's option; off by default: on CPU it needs a C++ toolchain, and each new batch
        shape compiles again, so pair it with a fixed ``batch_size``). Not applied to a
        ``model`` passed in.
    model
        an already built ``TimesFM_2p5_200M_torch`` (e.g. :func:`random_model`) to use instead
        of loading ``checkpoint``; it may be shared, each forecaster recompiles it for itself.
    """

    name = "timesfm"
    min_context = 1
    #: set by the ``auto`` factory (requested, chosen, reason); unset otherwise
    selection: dict[str, Any]

    def __init__(
        self,
        checkpoint: str | Path | None = None,
        max_context: int | None = None,
        horizon: int = 1,
        batch_size: int | None = None,
        flip_invariance: bool = False,
        normalize_inputs: bool = True,
        infer_is_positive: bool = True,
        device: str = "auto",
        torch_compile: bool = False,
        *,
        model: TimesFM_2p5_200M_torch | None = None,
        weights: str | None = None,
    ) -> None:
        if max_context is not None and not 1 <= max_context <= 16384 - 128:
            raise ForecasterError(f"max_context must be in [1, 16256], got {max_context}")
        if horizon < 1:
            raise ForecasterError(f"horizon must be >= 1, got {horizon}")
        if batch_size is not None and batch_size < 1:
            raise ForecasterError(f"batch_size must be >= 1, got {batch_size}")
        self.max_context = max_context
        self.horizon = horizon
        self.batch_size = batch_size
        self.flip_invariance = flip_invariance
        self.normalize_inputs = normalize_inputs
        self.infer_is_positive = infer_is_positive
        self.device = resolve_device(device)
        self.torch_compile = torch_compile
        if model is not None:
            _place(model, self.device)
            self.model = model
            self.info: dict[str, Any] = {
                "checkpoint": None,
                "source": "in-memory",
                "weights": weights or "unknown",
                "parameters": count_parameters(model),
            }
        else:
            if checkpoint is None:
                checkpoint = os.environ.get(ENV_CHECKPOINT) or DEFAULT_REPO_ID
            self.model, self.info = load_model(
                checkpoint, device=self.device, torch_compile=torch_compile
            )
        #: (max_context, max_horizon, per_core_batch_size) of the current compilation
        self._compiled: tuple[int, int, int] | None = None
        self._compiled_config: Any = None
        self.compiles = 0

    @classmethod
    def random(
        cls, size: TimesFMSize = FULL_SIZE, *, seed: int = 0, **options: Any
    ) -> TimesFMForecaster:
        """A forecaster on random weights of ``size`` (for timings and tests only)."""
        device = resolve_device(options.pop("device", "auto"))
        model = random_model(size, seed=seed, device=device)
        return cls(model=model, device=device, weights="random", **options)

    @property
    def weights_are_random(self) -> bool:
        return self.info.get("weights") == "random"

    def describe(self) -> dict:
        d: dict[str, Any] = {
            "name": self.name,
            "model": "TimesFM 2.5 (timesfm.TimesFM_2p5_200M_torch)",
            **self.info,
            "device": self.device,
            "max_context": self.max_context,
            "compiled_max_context": self._compiled[0] if self._compiled else None,
            "horizon": self.horizon,
            "batch_size": self.batch_size,
            "flip_invariance": self.flip_invariance,
            "normalize_inputs": self.normalize_inputs,
            "infer_is_positive": self.infer_is_positive,
            "torch_compile": self.torch_compile,
            "compiles": self.compiles,
        }
        selection = getattr(self, "selection", None)
        if selection:
            d["selection"] = selection
        return d

    # -- compilation -------------------------------------------------------------------------

    def _context_len(self, contexts: Sequence[np.ndarray]) -> int:
        """The compiled max_context: ``L`` rounded up to 32 (or the longest context so far)."""
        if self.max_context is not None:
            return round_up(self.max_context)
        longest = round_up(max(c.size for c in contexts))
        if self._compiled is not None:
            longest = max(longest, self._compiled[0])
        return min(longest, 16384 - 128)

    def _ensure_compiled(self, context: int, horizon: int, batch: int) -> None:
        """(Re)compile the package's decode closure when the shape or the owner changed."""
        from timesfm import ForecastConfig

        key = (context, round_up(max(horizon, self.horizon), 128), batch)
        if self._compiled == key and self.model.forecast_config is self._compiled_config:
            return
        self.model.compile(
            ForecastConfig(
                max_context=key[0],
                max_horizon=key[1],
                normalize_inputs=False,  # done here in float64, without the padding
                per_core_batch_size=key[2],
                force_flip_invariance=self.flip_invariance,
                infer_is_positive=False,  # done here on the raw values
            )
        )
        self._compiled = key
        self._compiled_config = self.model.forecast_config
        self.compiles += 1

    # -- forecasting -------------------------------------------------------------------------

    def _pad_and_normalise(
        self, contexts: list[np.ndarray], C: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Left-padded z-scores ``Z`` [N, C], pad mask, ``mu``, ``sigma`` and positivity.

        Vectorised per context length (usually one: every stream has ``L`` values). The
        last ``C`` values of each context are kept, as the package's ``forecast`` does.
        """
        N = len(contexts)
        Z = np.zeros((N, C))
        mask = np.ones((N, C), dtype=bool)
        mu = np.zeros(N)
        sigma = np.ones(N)
        positive = np.zeros(N, dtype=bool)
        lengths = np.fromiter((min(c.size, C) for c in contexts), dtype=np.int64, count=N)
        for n in np.unique(lengths):
            idx = np.flatnonzero(lengths == n)
            Y = np.stack([contexts[i][-n:] for i in idx])  # [G, n], a copy
            positive[idx] = (Y >= 0).all(axis=1)
            if self.normalize_inputs:
                # mu, sigma over the n real values only (never the padding)
                m = Y.mean(axis=1)
                sd = Y.std(axis=1)
                # a constant window keeps unit scale (the package's revin does so below 1e-6)
                sd = np.where(sd <= 1e-12 * np.maximum(1.0, np.abs(m)), 1.0, sd)
                mu[idx], sigma[idx] = m, sd
                # z = (y - mu) / sigma
                Y = (Y - m[:, None]) / sd[:, None]
            Z[idx, C - n :] = Y
            mask[idx, C - n :] = False
        return Z, mask, mu, sigma, positive

    def _forecast(self, contexts: list[np.ndarray], horizon: int) -> Forecast:
        C = self._context_len(contexts)
        N = len(contexts)
        B = self.batch_size or N
        self._ensure_compiled(C, horizon, B)
        Z, mask, mu, sigma, positive = self._pad_and_normalise(contexts, C)
        chunks = []
        for start in range(0, N, B):
            z, m = Z[start : start + B], mask[start : start + B]
            if len(z) < B:  # a fixed batch size: fill the last chunk with copies of a row
                fill = B - len(z)
                z = np.concatenate([z, np.repeat(z[-1:], fill, axis=0)])
                m = np.concatenate([m, np.repeat(m[-1:], fill, axis=0)])
            # the package's compiled decode, the function its forecast() runs per chunk
            _, q = self.model.compiled_decode(horizon, z, m)
            chunks.append(np.asarray(q, dtype=np.float64)[: min(B, N - start), :horizon])
        quantiles = np.concatenate(chunks)
        # y_hat = sigma * z_hat + mu, in float64
        quantiles *= sigma[:, None, None]
        quantiles += mu[:, None, None]
        if self.infer_is_positive:
            quantiles[positive] = np.maximum(quantiles[positive], 0.0)
        point = quantiles[:, :, MEDIAN_INDEX].copy()
        return Forecast(point=point, quantiles=quantiles)
