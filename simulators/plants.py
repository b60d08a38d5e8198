"""One registry of the plants, for evaluation harnesses: ``make_plant(name, seed=s).simulate(n)``.

Every plant it returns has ``simulate(N) -> (X [N, n], Y [N, m])``, ``step() -> y``, ``dt``
[s], ``noise_sd`` [m] (the sensor-noise sd of each output channel, to size attacks in noise
sd), ``channel_names`` (m names), ``nstates`` and ``noutputs``, and is deterministic given
``seed``.

Names:

- ``"mass-spring"``: :class:`~fmguard.simulators.lti.MassSpring` (paper Sec. IV-A; dt = 1).
- ``"ieee14"``: :class:`~fmguard.simulators.ieee14.IEEE14` (paper Sec. IV-B, as built).
- ``"ieee14-realistic"``: :class:`~fmguard.simulators.realistic.RealisticIEEE14`.
- ``"ieee14-pmu"``: the same with PMU-grade sensors (noise 10 % of each channel's spread).
- ``"quadtank"``: :class:`~fmguard.simulators.quadtank.QuadTank` (Johansson 2000).
- ``"thermal"``: :class:`~fmguard.simulators.thermal.ThermalZones` (3-zone RC building).
- ``"metric"``: :class:`~fmguard.simulators.metrics_feed.MetricFeed` (a univariate field
  metric: slow cycle, level shifts, flat stretches, heavy tails, integer counts; no physics).
- ``"water"``: :class:`~fmguard.simulators.water.WaterNetwork` (a water distribution
  network: Hazen-Williams pipes in loops, a pump switched by a storage tank's level, metered
  demands; mass balance ties flows and demands at every junction).
- ``"cstr"``: :class:`~fmguard.simulators.cstr.CSTR` (an exothermic jacketed reactor, Seborg's
  kinetics: PI temperature and level loops on sticky valves, a 2 s sample-and-hold analyser,
  feed and coolant disturbances).
- ``"ieee14-machines"``: :class:`~fmguard.simulators.machines.MachineGrid` (the IEEE 14-bus
  AC network with flux-decay machines, exciters, governors and AGC: a grid model independent
  of the swing equation the other grids share; 54 channels, PMU-grade sensors).

For the first two (whose classes predate this registry) ``noise_sd`` and ``channel_names``
are set on the instance here: sqrt(diag(Sigma_v)), and ``y1..ym`` / ``omega_i``, ``F_i-j``.
``overrides`` go to the class's constructor (for the realistic plants: any config field).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .base import Plant, SimulatorError
from .cstr import CSTR
from .ieee14 import IEEE14
from .lti import MassSpring
from .machines import MachineGrid
from .metrics_feed import MetricFeed
from .quadtank import QuadTank
from .realistic import RealisticIEEE14, channel_names_ieee14
from .thermal import ThermalZones
from .water import WaterNetwork


def _mass_spring(seed: int | None, **overrides) -> MassSpring:
    plant = MassSpring(seed=seed, **overrides)
    plant.noise_sd = np.sqrt(np.diag(plant.Sigma_v))
    plant.channel_names = tuple(f"y{i}" for i in range(1, plant.noutputs + 1))
    return plant


def _ieee14(seed: int | None, **overrides) -> IEEE14:
    plant = IEEE14(seed=seed, **overrides)
    plant.noise_sd = np.sqrt(np.diag(plant.Sigma_v))
    plant.channel_names = channel_names_ieee14(plant.lines)
    return plant


_FACTORIES: dict[str, Callable[..., Plant]] = {
    "mass-spring": _mass_spring,
    "ieee14": _ieee14,
    "ieee14-realistic": lambda seed, **kw: RealisticIEEE14(seed=seed, **kw),
    # the same grid with PMU-grade sensors: noise 10 % of each channel's spread
    "ieee14-pmu": lambda seed, **kw: RealisticIEEE14(seed=seed, **{"noise_fraction": 0.1, **kw}),
    "quadtank": lambda seed, **kw: QuadTank(seed=seed, **kw),
    "thermal": lambda seed, **kw: ThermalZones(seed=seed, **kw),
    "metric": lambda seed, **kw: MetricFeed(seed=seed, **kw),
    "water": lambda seed, **kw: WaterNetwork(seed=seed, **kw),
    "cstr": lambda seed, **kw: CSTR(seed=seed, **kw),
    "ieee14-machines": lambda seed, **kw: MachineGrid(seed=seed, **kw),
}

#: the names :func:`make_plant` accepts
PLANT_NAMES = tuple(_FACTORIES)


def make_plant(name: str, seed: int | None = None, **overrides) -> Plant:
    """The plant called ``name`` (one of :data:`PLANT_NAMES`), seeded with ``seed``.

    Examples
    --------
    >>> plant = make_plant("quadtank", seed=0)
    >>> x, y = plant.simulate(50)
    >>> y.shape, plant.channel_names, float(plant.dt)
    ((50, 4), ('h1', 'h2', 'h3', 'h4'), 0.02)
    """
    try:
        factory = _FACTORIES[name]
    except KeyError:
        raise SimulatorError(f"unknown plant {name!r}; known: {', '.join(PLANT_NAMES)}") from None
    return factory(seed, **overrides)
