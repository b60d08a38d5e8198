"""``fmguard evaluate``: the CLI and the writers of :mod:`fmguard.simulators.evaluate`.

    fmguard evaluate --plant mass-spring,ieee14 --attack all --detector paper,default \\
        --minutes 1 --trials 2 --out eval-out [--seed 0] [--forecaster ar]

writes ``DIR/evaluate.json`` (the :class:`~fmguard.simulators.evaluate.EvaluationResult`) and
``DIR/evaluate.md`` (one table per plant, rows attack x detector, the detection rule and the
forecaster).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from .evaluate import ATTACKS, DETECTORS, EvaluationError, EvaluationResult, run_evaluation

log = logging.getLogger(__name__)


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.2f} %"


def _num(v: float | None, unit: str = "") -> str:
    return "-" if v is None else f"{v:.3g}{unit}"


def _delay(steps: float | None, seconds: float | None) -> str:
    return "-" if steps is None else f"{steps:g} ({seconds:.3g} s)"


def evaluation_markdown(result: EvaluationResult) -> str:
    """The report: per plant one table, rows attack x detector (module docstring)."""
    c = result.config
    lines = [
        f"# fmguard evaluate (forecaster `{result.forecaster}`)",
        "",
        f"Every number below was produced by the `{result.forecaster}` forecaster "
        f"(`{json.dumps(c.forecaster_info)}`); they are not TimesFM numbers unless the "
        "forecaster says `timesfm` (and TimesFM with random weights is not TimesFM).",
        "",
        f"Plants {', '.join(c.plants)}; {c.trials} trial(s) per plant, seed {c.seed}, "
        f"{c.minutes:g} minute(s) requested per run; total wall time {result.wall_s:.1f} s.",
        "",
        "**Detection rule.** A trial detects the attack when the attack window's alarm count "
        "is implausible under the detector's nominal rate: the one-sided binomial tail "
        f"P(X >= alarms | Binomial(n, p_0)) < {c.p_detect:g}, n the tested steps in the window "
        "(online, sample delivered), p_0 = max(alpha_s, pooled alarm rate of the attack-free "
        "runs of the same plant and detector). A single false alarm is not a detection. "
        "**Paired control**: each trial's detector also runs on past k_a without the attack "
        "(same noise); if that control satisfies the rule on the window as early as the "
        "attacked stream, the trial is *confounded* (e.g. a lock-in already under way) and "
        "is not counted as detected; the control's alarm rate over the window is shown. "
        "**Delay**: steps from the attack start k_a to the first step at which the alarms so "
        "far already satisfy the rule (median and 90th percentile over detected trials; seconds "
        "= steps x dt). **Nominal rates**: alarms per tested step on the attacked run before "
        "k_a (pre-attack) and on a separate attack-free run (other seed) over all its online "
        "steps; **longest run**: the longest run of consecutive alarms on the attack-free run.",
        "",
        "Detectors: `paper` = Algorithm 1 with the paper's parameters for the plant "
        "(mass-spring L=50, T_w=51, T_c=20, theta=0.8, alpha_s=0.005; every other plant the "
        "IEEE 14-bus L=100, T_w=110, T_c=200, theta=1, alpha_s=0.001); `default` = the engine's "
        "defaults with the paper's alpha_s; `parity` = the default with the opt-in "
        "cross-channel parity test (it tests after learning 15,000, checking 3,750 and "
        "validating 7,500 non-alarmed samples); `one-step` = the default without its "
        "horizon test (each measurement against the forecast made h = 16 steps before it). "
        "The detector never sees attack times.",
        "",
    ]
    if c.detector_params:
        lines += [f"Set on every configuration: `{json.dumps(c.detector_params)}`.", ""]
    if c.plant_params:
        lines += [f"Set on every plant: `{json.dumps(c.plant_params)}`.", ""]
    for run in result.plants:
        rows = [r for r in result.rows if r.plant == run.plant]
        note = (
            f" (raised from the {run.steps_requested} requested, to fit warmup, calibration "
            "and an attack window)"
            if run.steps > run.steps_requested
            else ""
        )
        lines += [
            f"## {run.plant}",
            "",
            f"dt = {run.dt:g} s, {run.steps} steps = {run.steps * run.dt:g} s{note}; attack from "
            f"k_a = {run.k_a} (0-based); {len(run.channels)} channels; wall time "
            f"{run.wall_s:.1f} s.",
            *[f"\n**Note**: {n}." for n in run.notes],
            "",
            "| attack | detector | nominal rate pre-attack | nominal rate attack-free "
            "| longest nominal run | p_0 | detection rate | confounded | delay median "
            "| delay p90 | attack alarm rate | control alarm rate |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        has_tests = False
        for r in rows:
            if r.status != "ok":
                reason = (r.reason or "").splitlines()
                short = " ".join(s.strip() for s in reason[:3])[:160]
                lines.append(f"| {r.attack} | {r.detector} | {r.status}: {short} ||||||||||")
                continue
            has_tests = has_tests or r.tests is not None
            lines.append(
                f"| {r.attack} | {r.detector} | {_pct(r.nominal_alarm_rate_pre_attack)} "
                f"| {_pct(r.nominal_alarm_rate_attack_free)} | {r.longest_nominal_run} "
                f"| {_pct(r.null_rate)} | {r.detection_rate:.2f} "
                f"| {r.trials_confounded}/{r.trials} "
                f"| {_delay(r.delay_median_steps, r.delay_median_s)} "
                f"| {_delay(r.delay_p90_steps, r.delay_p90_s)} | {_pct(r.attack_alarm_rate)} "
                f"| {_pct(r.control_alarm_rate)} |"
            )
        primary = {r.attack: r.attack_info for r in rows if "primary_tau_p" in r.attack_info}
        if primary:
            lines.append("")
        for attack, info in primary.items():
            lines.append(
                f"- `{attack}` against the operator's chi-square detector g_p (tau_p = "
                f"{info['primary_tau_p']:.3f}, budget Delta tau* = {info['budget']:.3g}): g_p "
                f"alarm rate {_pct(info['primary_alarm_rate_attack'])} in the window (stealth "
                f"bound alpha_p + Delta alpha_p = {_pct(info['primary_stealth_bound'])}), "
                f"{_pct(info['primary_alarm_rate_before'])} before it."
            )
        parity = {
            r.detector: [t.attack_free_parity for t in r.per_trial]
            for r in rows
            if r.status == "ok" and any(t.attack_free_parity for t in r.per_trial)
        }
        if parity:
            lines += ["", "The parity test at the end of the attack-free runs:", ""]
            lines += [f"- {d}: {'; '.join(str(p) for p in ps)}" for d, ps in parity.items()]
        if has_tests:
            lines += ["", "Alarms by test (attack-free runs / attack window, all trials):", ""]
            for r in rows:
                if r.tests is not None:
                    lines.append(
                        f"- {r.attack} / {r.detector}: {json.dumps(r.tests['attack_free'])} / "
                        f"{json.dumps(r.tests['attack'])}"
                    )
        lines.append("")
    lines += ["## Attacks", ""]
    for name in c.attacks:
        desc = getattr(ATTACKS[name], "describe", "")
        lines.append(f"- `{name}`: {desc}")
    lines += [
        "",
        "Signal attacks act from k_a to the end of the run, sized in each channel's sensor-noise "
        "standard deviation; the Theorem attacks use the paper's budgets and lengths; "
        "an attack built for another plant is reported as n/a.",
    ]
    return "\n".join(lines) + "\n"


def write_results(result: EvaluationResult, out: Path) -> tuple[Path, Path]:
    out.mkdir(parents=True, exist_ok=True)
    j, md = out / "evaluate.json", out / "evaluate.md"
    j.write_text(result.model_dump_json(indent=2))
    md.write_text(evaluation_markdown(result))
    return j, md


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--plant", default="all", help="plants, comma-separated, or all (default: all)"
    )
    parser.add_argument(
        "--attack",
        default="all",
        help=f"attacks, comma-separated, or all ({', '.join(ATTACKS)})",
    )
    parser.add_argument(
        "--detector",
        default="all",
        help=f"detector configurations, comma-separated, or all ({', '.join(DETECTORS)})",
    )
    parser.add_argument("--minutes", type=float, default=1.0, help="minutes per run (1)")
    parser.add_argument("--trials", type=int, default=2, help="trials per plant (2)")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--seed", type=int, default=0, help="base seed (0)")
    parser.add_argument(
        "--alpha-s",
        type=float,
        default=None,
        help="nominal false-alarm rate of every detector (default: the paper's per plant)",
    )
    parser.add_argument(
        "--detector-params",
        type=json_object,
        default=None,
        metavar="JSON",
        help="detector parameters set on every configuration, e.g. '{\"parity_learn\": 90000}'",
    )
    parser.add_argument(
        "--plant-params",
        type=json_object,
        default=None,
        metavar="JSON",
        help="plant configuration fields set on every plant, e.g. '{\"noise_fraction\": 0.2}'",
    )
    parser.add_argument(
        "--forecaster",
        default="ar",
        choices=("ar", "timesfm", "persistence", "auto"),
        help="secondary detector's forecaster (default: ar, embedded)",
    )


def json_object(text: str) -> dict:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON: {exc}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError("must be a JSON object of parameters")
    return value


def run(args: argparse.Namespace) -> int:
    from fmguard.forecasters import make_forecaster

    try:
        forecaster = make_forecaster(args.forecaster)
    except (ImportError, OSError, RuntimeError, ValueError) as exc:
        log.error("cannot build the %r forecaster: %s", args.forecaster, exc)
        return 2
    try:
        result = run_evaluation(
            args.plant,
            args.attack,
            args.detector,
            args.minutes,
            args.trials,
            args.seed,
            forecaster,
            alpha_s=args.alpha_s,
            detector_params=args.detector_params,
            plant_params=args.plant_params,
        )
    except EvaluationError as exc:
        log.error("%s", exc)
        return 2
    _, md = write_results(result, args.out)
    print(md.read_text())
    return 0
