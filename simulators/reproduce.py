"""``fmguard reproduce SCENARIO``: the paper's experiments (Sec. IV), in-process and seeded.

Scenarios (paper parameters, field notes section 1):

==================  ==========================================================================
lti-replay          mass-spring, 3 sensors; record [50, 70], replay from k_a = 71 (eq. 6)
lti-stealthy        Theorem 1 attack, Delta tau* = 0.385 (Delta alpha_p = 0.00443), k = 81..100
lti-mitigation      single sensor C = [1 0] under the Theorem 1 attack; the observer is fed the
                    detector's mitigated estimate (y~ without alarm, forecast on alarm)
lti-adaptive        single sensor; SPSA attacker with query access to g_s (20 iterations),
                    warm-started from Theorem 1, scaled to the empirical FAR constraint
ieee14-replay       IEEE 14-bus; record [60, 70] + 310, replay from 71 + 310
ieee14-stealthy     Theorem 2 attack, Delta tau* = 5.87 (Delta alpha_p = 0.00924), k = 111..161
                    + 310
==================  ==========================================================================

The secondary detector is the engine's :class:`fmguard.engine.StreamDetector` (Algorithm 1)
with the chosen forecaster; all trials' detectors (nominal and attacked runs) are stepped
together by :func:`fmguard.engine.step_batch`, one forecaster call per time step. It never sees
the attack times, and its threshold comes from its configuration alone (``--threshold``:
the engine's ``exact`` finite-sample threshold by default, ``chi2`` for Prop. 1).

Time is 0-based (the first sample is y[0]); the secondary detector is online from sample
T_w + T_c (71 for the mass-spring: the paper's k_a = 71 is the first online sample).
IEEE 14-bus times are shifted by T_w + T_c = 310: the paper's replay (k_a = 71) and stealthy
(k_a = 111) attacks start before its own detector could be online (T_w = 110, T_c = 200), which
Algorithm 1 does not allow; shifting keeps the paper's attack lengths and the detector's clean
warmup and calibration.

Nominal runs use the same noise as the attacked runs (paired trials). Nominal false-alarm
rates are measured on the steps where the secondary detector is online, the same steps for g_s
and g_p.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .base import SimulatorError
from .evaluate_cli import json_object
from .metrics import alarm_metrics
from .params import IEEE, LTI  # the paper's parameters (Sec. IV)

log = logging.getLogger(__name__)

#: where the secondary detector's calibration length comes from (:meth:`Reproduction._windows`)
WINDOWS = ("paper", "profile")

SCENARIOS = (
    "lti-replay",
    "lti-stealthy",
    "lti-mitigation",
    "lti-adaptive",
    "ieee14-replay",
    "ieee14-stealthy",
)

#: the paper's TimesFM numbers, for the README and results.md (not measured here)
PAPER_NOTES = {
    "lti-replay": "TimesFM FAR 0.5 %, observer FAR 2.8 %; TimesFM alarms from k = 91 on",
    "lti-stealthy": "observer alarms at its nominal rate; TimesFM detects",
    "lti-mitigation": "TimesFM-protected observer has lower state error (Fig. 4)",
    "lti-adaptive": "oblivious deviation 0.637 vs adaptive 0.007 (91x), N = 10",
    "ieee14-replay": "TimesFM alarms throughout; EKF only initially; TimesFM FAR elevated",
    "ieee14-stealthy": "EKF raises no alarms; TimesFM detects in all trials",
}


# ---------------------------------------------------------------------- secondary detector
@dataclass
class SecondaryRun:
    """Algorithm 1 over R runs: g_s (NaN until online), alarms, mitigated estimates, tau_s."""

    g_s: np.ndarray
    alarm: np.ndarray
    estimate: np.ndarray
    tau_s: np.ndarray
    snapshots: dict = field(default_factory=dict)
    residual: np.ndarray | None = None


def run_secondary(Y: np.ndarray, config: dict, forecaster, snapshot_at=()) -> SecondaryRun:
    """Step one detector per run of ``Y`` [R, N, m] with :func:`step_batch`."""
    from fmguard.engine import DetectorConfig, StreamDetector, step_batch

    R, N, m = Y.shape
    cfg = DetectorConfig(m=m, **config)
    dets = [StreamDetector(cfg) for _ in range(R)]
    g_s = np.full((R, N), np.nan)
    alarm = np.zeros((R, N), dtype=bool)
    estimate = np.array(Y, copy=True)
    residual = np.full(Y.shape, np.nan)
    snaps = {}
    for k in range(N):
        if k in snapshot_at:
            snaps[k] = [copy.deepcopy(d) for d in dets]
        steps = step_batch([(d, Y[r, k]) for r, d in enumerate(dets)], forecaster)
        for r, s in enumerate(steps):
            if isinstance(s, Exception):
                raise s
            if s.g_s is not None:
                g_s[r, k] = s.g_s
            alarm[r, k] = s.alarm
            if s.estimate is not None:
                estimate[r, k] = s.estimate
            if s.residual is not None:
                residual[r, k] = s.residual
    tau_s = np.array([np.nan if d.tau_s is None else d.tau_s for d in dets])
    return SecondaryRun(g_s, alarm, estimate, tau_s, snaps, residual)


def query_g_s(snapshots, Y_window: np.ndarray, forecaster, measure=None):
    """The adaptive attacker's black-box oracle: ``measure(detector, step)`` of candidate
    offsets, stepped from detector snapshots taken at k_a (copies; the operator's detector
    is untouched). ``measure`` defaults to ``g_s`` (the paper's attacker, Sec. IV-A.4);
    :func:`fmguard.engine.margins.overall_margin` is the attacker that sees every test."""
    from fmguard.engine import step_batch

    def query(a: np.ndarray, rows: np.ndarray) -> np.ndarray:
        clones = [copy.deepcopy(snapshots[r]) for r in rows]
        g = np.empty(a.shape[:2])
        for i in range(a.shape[1]):
            steps = step_batch(
                [
                    (c, Y_window[r, i] + a[p, i])
                    for p, (c, r) in enumerate(zip(clones, rows, strict=True))
                ],
                forecaster,
            )
            for p, s in enumerate(steps):
                if isinstance(s, Exception):
                    raise s
                if measure is not None:
                    g[p, i] = measure(clones[p], s)
                else:
                    g[p, i] = np.nan if s.g_s is None else s.g_s
        return g

    return query


# ---------------------------------------------------------------------- primary detectors
def run_observer(obs_factory, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Luenberger observer over a batch Y [B, N, m] -> (g_p [B, N], x_hat [B, N, n])."""
    obs = obs_factory(Y.shape[0])
    G, Xh = [], []
    for k in range(Y.shape[1]):
        x_hat, _, g_p = obs.update(Y[:, k])
        G.append(g_p)
        Xh.append(x_hat)
    return np.stack(G, axis=1), np.stack(Xh, axis=1)


def run_ekf(ekf_factory, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One operator EKF per trial -> (g_p [B, N], x_hat[k|k-1] [B, N, n])."""
    G, Xh = [], []
    for b in range(Y.shape[0]):
        ekf = ekf_factory()
        steps = [ekf.update(y) for y in Y[b]]
        G.append([s.g_p for s in steps])
        Xh.append([s.x_hat for s in steps])
    return np.array(G), np.array(Xh)


def shapiro_pass(residuals: np.ndarray, level: float = 0.05) -> int:
    """Channels of ``residuals`` [n, m] whose Shapiro-Wilk test passes at ``level``
    (the paper's remark in Sec. IV-B: 32 (EKF) / 31 (TimesFM) of 34 at 5 %)."""
    from scipy.stats import shapiro

    return int(sum(shapiro(residuals[:, i]).pvalue > level for i in range(residuals.shape[1])))


# ---------------------------------------------------------------------- runner
class Reproduction:
    """Shared state of one ``fmguard reproduce`` call (forecaster, seeds, nominal-run cache)."""

    def __init__(
        self,
        forecaster,
        trials: int | None,
        seed: int,
        threshold: str,
        out: Path,
        figures: bool = True,
        profile: str = "default",
        windows: str | None = None,
        tests: tuple[str, ...] | None = None,
        detector_params: dict | None = None,
    ) -> None:
        self.forecaster = forecaster
        # every number is labelled with the forecaster that produced it; random weights say so
        self.label = forecaster.name + (
            "-random-weights" if getattr(forecaster, "weights_are_random", False) else ""
        )
        self.forecaster_info = forecaster.describe()
        self.trials_override = trials
        self.seed = seed
        self.threshold = threshold
        self.profile = profile
        #: ``paper``: the paper's T_c (20, 200) for the secondary detector; ``profile``: the
        #: profile's own calibration length (the default profile's ``max(500, 20 m)``), the
        #: attacks shifted so they start as far after calibration as in the paper
        self.windows = windows or ("paper" if profile == "paper" else "profile")
        if self.windows not in WINDOWS:
            raise SimulatorError(f"windows must be one of {WINDOWS}, got {self.windows!r}")
        #: the secondary detector's tests (None: the profile's)
        self.tests = tests
        #: :class:`fmguard.engine.DetectorParams` fields set on the secondary detector
        self.detector_params = dict(detector_params or {})
        self.out = out
        self.figures = figures
        self._groups: dict[str, dict] = {}

    def trials(self, default: int) -> int:
        return self.trials_override or default

    # ------------------------------------------------------------------ plants
    def group(self, name: str) -> dict:
        """Plant runs, nominal primary and nominal secondary results (cached per plant)."""
        if name in self._groups:
            return self._groups[name]
        from .ieee14 import IEEE14
        from .lti import MassSpring
        from .observer import LuenbergerObserver

        if name in ("lti3", "lti1"):
            m = 3 if name == "lti3" else 1
            B, (N, shift, det) = self.trials(LTI.trials), self._windows(LTI, m)
            plant = MassSpring(
                C="three" if name == "lti3" else "single",
                trials=B,
                seed=self.seed * 1000 + (1 if name == "lti3" else 2),
            )
            X, Y = plant.simulate(N)

            def factory(b, plant=plant):
                return LuenbergerObserver(
                    plant.A, plant.C, Sigma_v=plant.Sigma_v, alpha_p=LTI.alpha_p, trials=b
                )

            primary = factory(1)
            g = self._primary_group(plant, X, Y, factory, run_observer, det, primary.tau_p)
            g["primary"] = primary
        elif name == "ieee14":
            from .ekf import ekf_for

            B, (N, shift, det) = self.trials(IEEE.trials), self._windows(IEEE, IEEE.m)
            plant = IEEE14(trials=B, seed=self.seed * 1000 + 3)
            model = IEEE14()
            X, Y = plant.simulate(N)

            def factory(model=model):
                return ekf_for(model, alpha_p=IEEE.alpha_p)

            g = self._primary_group(model, X, Y, factory, run_ekf, det, factory().tau_p)
            g["z_p0"] = np.array([ekf_step[1] for ekf_step in map(factory().update, Y[0])])
        else:
            raise SimulatorError(f"unknown plant group {name!r}")
        g["shift"] = shift
        t = time.perf_counter()
        g["sec"] = run_secondary(
            g["Y"],
            g["detector"],
            self.forecaster,
            snapshot_at=(LTI.stealthy.k_a + shift,) if name == "lti1" else (),
        )
        log.info("%s nominal secondary run: %.1f s", name, time.perf_counter() - t)
        self._groups[name] = g
        return g

    def _windows(self, params, m: int) -> tuple[int, int, dict]:
        """``(N, shift, detector config)`` of a plant's runs under :attr:`windows`.

        The detector takes the paper's ``L``, ``T_w``, ``theta`` and ``alpha_s``, and its
        ``T_c`` from the paper (``windows="paper"``) or from the profile (``"profile"``:
        :class:`fmguard.engine.DetectorConfig`'s default for ``m``). ``shift`` moves every
        attack time so that it starts as many samples after the detector is online as in
        the paper: ``0`` for the mass-spring at the paper's windows (its attacks start at
        ``T_w + T_c = 71`` or later), ``T_w + T_c`` for the IEEE 14-bus grid (the paper's
        attack times fall inside its own detector's calibration; module docstring). The runs
        grow by as much as the detector's online time moved, so every attack has the
        paper's length and the same number of nominal samples after it.
        """
        from fmguard.engine import DetectorConfig

        # the profile decides the rest (``paper``: Algorithm 1 with the chosen threshold;
        # ``default``: the engine's default tests and calibrated threshold)
        det = dict(params.detector.config(), profile=self.profile)
        if self.windows == "profile":
            del det["T_c"]
        if self.profile == "paper":
            det["threshold"] = self.threshold
        if self.tests is not None:
            det["tests"] = tuple(self.tests)
        det.update(self.detector_params)
        cfg = DetectorConfig(m=m, **det)
        assert cfg.T_w is not None  # resolved: L + 1 unless given
        det["T_c"] = cfg.calibration_length  # resolved, so the runs and rows say it
        online = cfg.T_w + cfg.calibration_length
        moved = online - params.detector.online  # how far the detector's online time moved
        return params.N + moved, params.offset + moved, det

    def _primary_group(self, plant, X, Y, factory, run, det: dict, tau_p: float) -> dict:
        """The nominal run of one plant group: true states X, outputs Y [B, N, m], the primary
        detector (``factory`` for ``run``) over Y, and the secondary detector's config
        ``det`` (:meth:`_windows`)."""
        g_p, x_hat = run(factory, Y)
        return {
            "plant": plant,
            "X": X,
            "Y": Y,
            "g_p": g_p,
            "x_hat": x_hat,
            "N": Y.shape[1],
            "factory": factory,
            "tau_p": tau_p,
            "detector": det,
            "online": det["T_w"] + det["T_c"],
            "run_primary": lambda Yt: run(factory, Yt),
        }

    # ------------------------------------------------------------------ rows
    def rows(
        self,
        scenario: str,
        g: dict,
        Yt: np.ndarray,
        sec: SecondaryRun,
        g_p_att,
        attack_window,
        extra_gs=None,
        extra_gp=None,
    ) -> list[dict]:
        eval_window = (g["online"], g["N"])
        out = []
        for det, nom, att, thr in (
            ("g_s", g["sec"].alarm, sec.alarm, float(np.nanmedian(g["sec"].tau_s))),
            ("g_p", g["g_p"] > g["tau_p"], g_p_att > g["tau_p"], float(g["tau_p"])),
        ):
            row = {
                "scenario": scenario,
                "forecaster": self.label if det == "g_s" else None,
                "detector": det,
                "trials": int(Yt.shape[0]),
            }
            row.update(alarm_metrics(nom, att, eval_window, attack_window))
            row.update(
                {
                    "threshold": thr,
                    "attack_window": list(attack_window),
                    "eval_window": list(eval_window),
                }
            )
            if det == "g_s":
                row["threshold_kind"] = self.threshold if self.profile == "paper" else "empirical"
                row["profile"] = self.profile
                row.update(extra_gs or {})
            else:
                row.update(extra_gp or {})
            out.append(row)
        # forecaster label on every row: g_p rows belong to a run with that forecaster too
        for row in out:
            row["forecaster"] = self.label
        return out

    def figure(self, scenario, g, Yt, sec, g_p_att, attack_window, channel, label):
        if not self.figures:
            return
        from .figures import detection_figure

        detection_figure(
            self.out / f"{scenario}.png",
            f"{scenario} ({self.label} forecaster, {Yt.shape[0]} trials)",
            label,
            g["Y"][0, :, channel],
            Yt[0, :, channel],
            (g["sec"].g_s, sec.g_s),
            float(np.nanmedian(g["sec"].tau_s)),
            (g["g_p"], g_p_att),
            g["tau_p"],
            attack_window,
            self.label,
        )

    # ------------------------------------------------------------------ scenarios
    def _replay(self, scenario: str, group: str, params, channel: int, label: str) -> list[dict]:
        from .attacks import ReplayAttack

        g = self.group(group)
        offset = g["shift"]
        att = ReplayAttack(params.kappa_0 + offset, params.kappa_1 + offset, params.k_a + offset)
        Yt = np.stack([att.apply(k, g["Y"][:, k]) for k in range(g["N"])], axis=1)
        sec = run_secondary(Yt, g["detector"], self.forecaster)
        g_p_att, _ = g["run_primary"](Yt)
        window = (att.k_a, g["N"])
        extra = {"kappa": [att.kappa_0, att.kappa_1], "k_a": att.k_a}
        extra_s, extra_p = dict(extra), dict(extra)
        if "z_p0" in g:
            # Gaussianity of nominal residuals, trial 0, online window (paper's remark, IV-B)
            on = slice(g["online"], g["N"])
            extra_s["shapiro_pass_5pct"] = shapiro_pass(g["sec"].residual[0, on])
            extra_p["shapiro_pass_5pct"] = shapiro_pass(g["z_p0"][on])
        self.figure(scenario, g, Yt, sec, g_p_att, window, channel, label)
        return self.rows(scenario, g, Yt, sec, g_p_att, window, extra_s, extra_p)

    def lti_replay(self):
        return self._replay("lti-replay", "lti3", LTI.replay, 0, "y_1[k]")

    def ieee14_replay(self):
        return self._replay(
            "ieee14-replay",
            "ieee14",
            IEEE.replay,
            IEEE.w_state - 13,
            "omega_2[k]",
        )

    def lti_theorem1(self, g: dict):
        from .attacks import StealthyLTIAttack

        return StealthyLTIAttack.from_observer(
            g["primary"],
            delta_alpha_p=LTI.delta_alpha_p,
            w=LTI.w,
            k_a=LTI.stealthy.k_a + g["shift"],
            T=LTI.stealthy.T + g["shift"],
        )

    def lti_stealthy(self):
        g = self.group("lti3")
        att = self.lti_theorem1(g)
        Yt = np.stack([att.apply(k, g["Y"][:, k]) for k in range(g["N"])], axis=1)
        sec = run_secondary(Yt, g["detector"], self.forecaster)
        g_p_att, x_hat_att = g["run_primary"](Yt)
        window = (att.k_a, att.T)
        dev = (x_hat_att[:, att.T] - g["x_hat"][:, att.T]) @ att.w
        info = {
            "k_a": att.k_a,
            "T": att.T,
            "budget": att.budget,
            "stealth_bound": LTI.alpha_p + LTI.delta_alpha_p,
            "deviation_closed_form": att.expected_deviation,
            "deviation_measured": float(np.mean(dev)),
        }
        self.figure("lti-stealthy", g, Yt, sec, g_p_att, window, 0, "y_1[k]")
        return self.rows("lti-stealthy", g, Yt, sec, g_p_att, window, info, info)

    def ieee14_stealthy(self):
        from .attacks import StealthyEKFAttack

        g = self.group("ieee14")
        o = g["shift"]
        k_a, T = IEEE.stealthy.k_a + o, IEEE.stealthy.T + o
        w = np.zeros(g["plant"].nstates)
        w[IEEE.w_state] = 1.0
        Yt, pred, real = np.empty_like(g["Y"]), [], []
        for b in range(g["Y"].shape[0]):
            att = StealthyEKFAttack(
                g["factory"](), delta_alpha_p=IEEE.delta_alpha_p, w=w, k_a=k_a, T=T
            )
            for k in range(g["N"]):
                Yt[b, k] = att.apply(k, g["Y"][b, k])
                if k == T - 1:
                    real.append(att.deviation())
            pred.append(att.predicted_deviation)
        sec = run_secondary(Yt, g["detector"], self.forecaster)
        g_p_att, _ = g["run_primary"](Yt)
        window = (k_a, T)
        info = {
            "k_a": k_a,
            "T": T,
            "budget": att.budget,
            "stealth_bound": IEEE.alpha_p + IEEE.delta_alpha_p,
            "deviation_predicted": float(np.mean(pred)),
            "deviation_measured": float(np.mean(real)),
        }
        self.figure("ieee14-stealthy", g, Yt, sec, g_p_att, window, IEEE.w_state - 13, "omega_2[k]")
        return self.rows("ieee14-stealthy", g, Yt, sec, g_p_att, window, info, info)

    def lti_mitigation(self):
        from .attacks import BiasAttack

        g = self.group("lti1")
        att = self.lti_theorem1(g)
        Yt = np.stack([att.apply(k, g["Y"][:, k]) for k in range(g["N"])], axis=1)
        sec = run_secondary(Yt, g["detector"], self.forecaster)
        g_p_att, x_unprot = g["run_primary"](Yt)
        # Sec. IV-A.3: the observer is fed the detector's estimate (forecast on alarm)
        _, x_prot = g["run_primary"](sec.estimate)
        e_un = np.linalg.norm(x_unprot - g["X"], axis=-1)
        e_pr = np.linalg.norm(x_prot - g["X"], axis=-1)
        e_nom = np.linalg.norm(g["x_hat"] - g["X"], axis=-1)
        a, T, N = att.k_a, att.T, g["N"]
        info = {
            "k_a": a,
            "T": T,
            "budget": att.budget,
            "state_error_nominal": float(e_nom[:, a:N].mean()),
            "state_error_unprotected": float(e_un[:, a:N].mean()),
            "state_error_protected": float(e_pr[:, a:N].mean()),
            "state_error_unprotected_at_T": float(e_un[:, T].mean()),
            "state_error_protected_at_T": float(e_pr[:, T].mean()),
            "state_error_window": [a, N],
        }
        # the same protection against a constant bias on the only sensor (detectable at once)
        bias = BiasAttack(LTI.mitigation_bias, k_a=a)
        Yb = np.stack([bias.apply(k, g["Y"][:, k]) for k in range(N)], axis=1)
        sec_b = run_secondary(Yb, g["detector"], self.forecaster)
        _, xb_un = g["run_primary"](Yb)
        _, xb_pr = g["run_primary"](sec_b.estimate)
        info.update(
            {
                "bias": LTI.mitigation_bias,
                "bias_g_s_detection_rate": float(sec_b.alarm[:, a:N].any(axis=1).mean()),
                "state_error_bias_unprotected": float(
                    np.linalg.norm(xb_un - g["X"], axis=-1)[:, a:N].mean()
                ),
                "state_error_bias_protected": float(
                    np.linalg.norm(xb_pr - g["X"], axis=-1)[:, a:N].mean()
                ),
            }
        )
        window = (a, T)
        self.figure("lti-mitigation-detection", g, Yt, sec, g_p_att, window, 0, "y_1[k]")
        if self.figures:
            from .figures import mitigation_figure

            mitigation_figure(self.out / "lti-mitigation.png", e_un, e_pr, window, self.label)
        return self.rows("lti-mitigation", g, Yt, sec, g_p_att, window, info, info)

    def lti_adaptive(self):
        g = self.group("lti1")
        base = self.lti_theorem1(g)
        a, T = base.k_a, base.T
        n_tr = min(g["Y"].shape[0], self.trials(LTI.adaptive_trials))
        Y = g["Y"][:n_tr]
        snaps = g["sec"].snapshots[a][:n_tr]
        tau_s = np.array([s.tau_s for s in snaps])
        window = (a, T)
        spsa, u, Y_adp, sec_adp, g_p_adp, dev_adp = self._spsa_attack(
            g, base, snaps, Y, window, tau_s, self.seed * 1000 + 7
        )
        Y_obl = np.stack([base.apply(k, Y[:, k]) for k in range(g["N"])], axis=1)
        sec_obl = run_secondary(Y_obl, g["detector"], self.forecaster)
        _, xo = g["run_primary"](Y_obl)
        dev_obl = (xo[:, T] - g["x_hat"][:n_tr, T]) @ np.asarray(LTI.w)
        obl = alarm_metrics(g["sec"].alarm[:n_tr], sec_obl.alarm, (g["online"], g["N"]), window)
        info = {
            "k_a": a,
            "T": T,
            "budget": base.budget,
            "spsa_iterations": spsa.iterations,
            "spsa_queries": spsa.queries,
            "scale_mean": float(np.mean(spsa.scale)),
            "deviation_oblivious": float(np.mean(dev_obl)),
            "deviation_adaptive": float(np.mean(dev_adp)),
            "deviation_adaptive_predicted": float(np.mean(spsa.deviation(u))),
            "deviation_ratio": float(np.mean(dev_obl) / np.mean(dev_adp))
            if np.mean(dev_adp) != 0
            else None,
            "oblivious_g_s_attack_alarm_rate": obl["attack_alarm_rate"],
            "oblivious_g_s_detection_rate": obl["detection_rate"],
        }
        # the attacker that sees every test: the same search on the largest test margin of
        # each step (fmguard.engine.margins.overall_margin: > 1 exactly where the detector
        # alarms, so every threshold is 1); with --profile paper the one test is g_s
        from fmguard.engine.margins import overall_margin

        every, _, _, sec_all, _, dev_all = self._spsa_attack(
            g, base, snaps, Y, window, np.ones(n_tr), self.seed * 1000 + 8, overall_margin
        )
        got = alarm_metrics(g["sec"].alarm[:n_tr], sec_all.alarm, (g["online"], g["N"]), window)
        info.update(
            {
                "all_tests_deviation": float(np.mean(dev_all)),
                "all_tests_scale_mean": float(np.mean(every.scale)),
                "all_tests_deviation_ratio": float(np.mean(dev_obl) / np.mean(dev_all))
                if np.mean(dev_all) != 0
                else None,
                "all_tests_detection_rate": got["detection_rate"],
                "all_tests_attack_alarm_rate": got["attack_alarm_rate"],
                "all_tests_queries": every.queries,
            }
        )
        if self.figures:
            from .figures import adaptive_figure

            adaptive_figure(
                self.out / "lti-adaptive.png",
                sec_obl.g_s,
                sec_adp.g_s,
                float(np.nanmedian(tau_s)),
                {"oblivious": dev_obl, "adaptive": dev_adp},
                window,
                self.label,
            )
        gs = {
            **g,
            "sec": SecondaryRun(
                g["sec"].g_s[:n_tr],
                g["sec"].alarm[:n_tr],
                g["sec"].estimate[:n_tr],
                g["sec"].tau_s[:n_tr],
            ),
            "g_p": g["g_p"][:n_tr],
        }
        return self.rows("lti-adaptive", gs, Y_adp, sec_adp, g_p_adp, window, info, info)

    def _spsa_attack(self, g, base, snaps, Y, window, tau_s, seed, measure=None):
        """One adaptive attacker of ``lti-adaptive``: SPSA (:class:`SPSAAttacker`) against the
        oracle ``measure`` over thresholds ``tau_s`` (:func:`query_g_s`), its attack injected
        into ``Y`` over ``window`` and run through both detectors. Returns ``(attacker, u,
        attacked Y, secondary run, g_p, deviation w' (x[T] - x_hat[T]) per trial)``."""
        from .attacks.adaptive import SPSAAttacker

        a, T = window
        spsa = SPSAAttacker(
            base,
            alpha_s=g["detector"]["alpha_s"],
            tau_s=tau_s,
            iterations=LTI.spsa_iterations,
            seed=seed,
        )
        u = spsa.design(query_g_s(snaps, Y[:, a:T], self.forecaster, measure))
        Y_att = Y.copy()
        Y_att[:, a:T] += spsa.attack_of(u)
        sec = run_secondary(Y_att, g["detector"], self.forecaster)
        g_p, x = g["run_primary"](Y_att)
        dev = (x[:, T] - g["x_hat"][: Y.shape[0], T]) @ np.asarray(LTI.w)
        return spsa, u, Y_att, sec, g_p, dev

    def run(self, scenario: str) -> list[dict]:
        fn = {
            "lti-replay": self.lti_replay,
            "lti-stealthy": self.lti_stealthy,
            "lti-mitigation": self.lti_mitigation,
            "lti-adaptive": self.lti_adaptive,
            "ieee14-replay": self.ieee14_replay,
            "ieee14-stealthy": self.ieee14_stealthy,
        }[scenario]
        t = time.perf_counter()
        rows = fn()
        wall = time.perf_counter() - t
        for r in rows:
            r["wall_s"] = round(wall, 2)
        log.info("%s: %.1f s", scenario, wall)
        return rows


# ---------------------------------------------------------------------- output
def _fmt(v, pct=True):
    if v is None:
        return "-"
    return f"{100 * v:.2f} %" if pct else f"{v:g}"


def results_markdown(rows: list[dict], meta: dict) -> str:
    lines = [
        f"# fmguard reproduce: results (forecaster `{meta['forecaster']}`)",
        "",
        f"Measured on this machine with the `{meta['forecaster']}` forecaster as the secondary "
        f"detector g_s; profile `{meta.get('profile', 'default')}`, seed {meta['seed']}, "
        f"threshold `{meta['threshold']}` (paper profile), "
        f"total {meta['wall_s']:.1f} s. These are not TimesFM numbers unless the forecaster "
        "says `timesfm` (and TimesFM with random weights is not TimesFM).",
        "",
        f"Forecaster: `{json.dumps(meta.get('forecaster_info', {}))}`",
        "",
        *(
            [f"Set on the secondary detector: `{json.dumps(meta['detector_params'])}`.", ""]
            if meta.get("detector_params")
            else []
        ),
        "| scenario | detector | trials | nominal FAR | attack alarm rate | detection rate "
        "| median delay | notes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        notes = []
        if r["detector"] == "g_p":
            for key in (
                "budget",
                "stealth_bound",
                "deviation_closed_form",
                "deviation_predicted",
                "deviation_measured",
                "deviation_oblivious",
                "deviation_adaptive",
                "all_tests_deviation",
                "state_error_nominal",
                "state_error_unprotected",
                "state_error_protected",
                "state_error_bias_unprotected",
                "state_error_bias_protected",
            ):
                if key in r:
                    notes.append(f"{key}={r[key]:.4g}")
        else:
            if "oblivious_g_s_detection_rate" in r:
                notes.append(
                    f"oblivious attack: detection {r['oblivious_g_s_detection_rate']:.2f}"
                    f", alarm rate {100 * r['oblivious_g_s_attack_alarm_rate']:.1f} %"
                )
            if "all_tests_deviation" in r:
                notes.append(
                    f"attacker querying every test: scale {r['all_tests_scale_mean']:.2f}, "
                    f"deviation {r['all_tests_deviation']:.4g}, "
                    f"detection {r['all_tests_detection_rate']:.2f}"
                )
            notes.append(f"tau_s={r['threshold']:.3g}")
        if "shapiro_pass_5pct" in r:
            notes.append(f"Shapiro-Wilk: {r['shapiro_pass_5pct']}/34 channels pass at 5 %")
        delay = "-" if r["median_delay"] is None else f"{r['median_delay']:g}"
        name = r["detector"] + (f" ({r['forecaster']})" if r["detector"] == "g_s" else "")
        lines.append(
            f"| {r['scenario']} | {name} | {r['trials']} | {_fmt(r['nominal_far'])} | "
            f"{_fmt(r['attack_alarm_rate'])} | {_fmt(r['detection_rate'], pct=False)} | {delay} "
            f"| {'; '.join(notes)} |"
        )
    lines += ["", "Paper (TimesFM, not measured here):", ""]
    for s in dict.fromkeys(r["scenario"] for r in rows):
        lines.append(f"- {s}: {PAPER_NOTES[s]}")
    lines += [
        "",
        "Wall time per scenario (s): "
        + ", ".join(
            f"{s} {next(r['wall_s'] for r in rows if r['scenario'] == s)}"
            for s in dict.fromkeys(r["scenario"] for r in rows)
        ),
    ]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------- CLI
def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", choices=(*SCENARIOS, "all"), help="experiment to run")
    parser.add_argument(
        "--forecaster",
        default="ar",
        choices=("ar", "timesfm", "persistence", "auto"),
        help="secondary detector's forecaster (default: ar, embedded)",
    )
    parser.add_argument(
        "--trials",
        type=int,
        default=None,
        help="Monte-Carlo trials (default: paper's, 20 LTI / 10 IEEE-14)",
    )
    parser.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    parser.add_argument("--out", type=Path, default=Path("results"), help="output directory")
    parser.add_argument(
        "--threshold",
        choices=("exact", "chi2"),
        default="exact",
        help="tau_s: engine's finite-sample 'exact' (default) or Prop. 1 'chi2'",
    )
    parser.add_argument(
        "--profile",
        choices=("default", "paper"),
        default="default",
        help="secondary detector: the engine's default profile, or Algorithm 1 as written",
    )
    parser.add_argument(
        "--windows",
        choices=WINDOWS,
        default=None,
        help="the secondary detector's T_c: the paper's (20, 200) or the profile's own "
        "(default profile: max(500, 20 m)), the attacks shifted to start as long after "
        "calibration as in the paper (default: 'profile' for --profile default, 'paper' "
        "for --profile paper)",
    )
    parser.add_argument(
        "--tests",
        default=None,
        help="comma-separated tests of the secondary detector (default: the profile's; e.g. "
        "step,cusum,lower,replay,horizon)",
    )
    parser.add_argument(
        "--detector-params",
        type=json_object,
        default=None,
        metavar="JSON",
        help="secondary detector parameters (DetectorParams fields), e.g. "
        "'{\"horizon_halflife\": 272}'",
    )
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")


def run(args: argparse.Namespace) -> int:
    from fmguard.forecasters import make_forecaster

    if args.trials is not None and args.trials < 1:
        raise SystemExit("--trials must be >= 1")
    from fmguard.api.config import one_line  # "field: message; ..." of a pydantic error
    from fmguard.engine import DetectorParams

    params = args.detector_params or {}
    try:  # an unknown name or a bad value, before anything runs
        DetectorParams.model_validate(params)
    except ValueError as exc:
        log.error("--detector-params: %s", one_line(exc))
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        forecaster = make_forecaster(args.forecaster)
    except (ImportError, OSError, RuntimeError, ValueError) as exc:
        log.error("cannot build the %r forecaster: %s", args.forecaster, exc)
        return 2
    rep = Reproduction(
        forecaster,
        args.trials,
        args.seed,
        args.threshold,
        args.out,
        figures=not args.no_figures,
        profile=args.profile,
        windows=args.windows,
        tests=tuple(args.tests.split(",")) if args.tests else None,
        detector_params=params,
    )
    names = SCENARIOS if args.scenario == "all" else (args.scenario,)
    t = time.perf_counter()
    rows: list[dict] = []
    for name in names:
        rows.extend(rep.run(name))
    meta = {
        "forecaster": rep.label,
        "forecaster_info": rep.forecaster_info,
        "seed": args.seed,
        "threshold": args.threshold,
        "profile": args.profile,
        "windows": rep.windows,
        "tests": list(rep.tests) if rep.tests else "profile",
        "detector_params": params,
        "wall_s": time.perf_counter() - t,
    }
    (args.out / "results.json").write_text(json.dumps(rows, indent=2))
    (args.out / "results.md").write_text(results_markdown(rows, meta))
    print((args.out / "results.md").read_text())
    return 0
