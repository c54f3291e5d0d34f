"""The report of :func:`train.evaluate.evaluate`: report.md, metrics.csv, metrics.json,
figures/*.png and gifs/*.gif in one folder. The safety matrix and the findings
in report.md come from :mod:`train.safety`.

Every number comes from :func:`platoon_gym.metrics.episode_metrics` (one record
per episode) or :func:`platoon_gym.frequency_response.empirical_string_gain`;
tables are :func:`platoon_gym.tables.markdown_table`, figures
:mod:`platoon_gym.plotting`. Aggregates over cases are max / min / counts / means
of those per-episode numbers, named in each table's header.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
from matplotlib.ticker import NullFormatter

from platoon_gym.env import PlatoonEnv
from platoon_gym.plotting import DPI, plot_metric_comparison, plot_string_gain, plot_time_series
from platoon_gym.rollout import rollout
from platoon_gym.tables import SUMMARY_COLUMNS, markdown_table
from platoon_gym.train.jobs import Job, Jobs
from platoon_gym.train.policies import LearnedPolicy
from platoon_gym.train.safety import (SAFETY_COLUMNS, aggregate, findings, finished, group_tables, nanmean,
                                      safety_matrix, safety_rows)
from platoon_gym.train.suites import LIMITS, ORDERINGS, SCENARIOS, TAU_RANGE, Case, case_env_kwargs, group_cases

#: per-episode table: (key, header); lists are per pair (i-1, i), e from (2,3), a from (1,2), u from (2,3)
EPISODE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("case", "case"), ("spacing_error_rms_max", "RMS e [m]"), ("spacing_error_peak_max", "peak \\|e\\| [m]"),
    ("ratio_e_peak", "e ratios (2,3)..."), ("ratio_a_peak", "a ratios (1,2)..."), ("ratio_u_peak", "u ratios (2,3)..."),
    ("head_to_tail_e_peak", "e tail/2"), ("head_to_tail_a_peak", "a tail/2"), ("head_to_tail_u_peak", "u tail/2"),
    ("worst_ratio", "worst ratio"), ("string_stable", "string stable"), ("minimum_gap", "min gap [m]"),
    ("collided", "collision"), ("saturation_fraction_max", "saturated [%]"),
    ("control_effort_max", "effort RMS u [m/s^2]"), ("jerk_rms_max", "jerk RMS [m/s^3]"), ("return", "return"),
)


#: zlib level 1 for the figures' PNGs: the same pixels, written in two thirds of the time of the default level 6
#: (30 instead of 43 ms a figure) for files ~15 % larger
PNG_OPTIONS = {"compress_level": 1}


def _save_png(figure: Any, path: Path) -> None:
    """``figure`` as a PNG at :data:`DPI`: drawn on its Agg canvas and written by Pillow, the pixels of
    ``figure.savefig(path, dpi=DPI)`` (same dpi, facecolor, no bbox cropping; with its Software and dpi
    entries) without savefig's own work around the draw, a sixth of a figure's time."""
    import matplotlib
    from PIL import Image, PngImagePlugin

    figure.set_dpi(DPI)
    figure.canvas.draw()
    width, height = figure.canvas.get_width_height()
    image = Image.frombuffer("RGBA", (width, height), figure.canvas.buffer_rgba(), "raw", "RGBA", 0, 1)
    info = PngImagePlugin.PngInfo()
    info.add_text("Software", f"Matplotlib version{matplotlib.__version__}, https://matplotlib.org/")
    image.save(path, format="png", dpi=(DPI, DPI), pnginfo=info, **PNG_OPTIONS)


def json_safe(value: Any) -> Any:
    """``value`` with NaN as None (null) and infinities as "inf" / "-inf", for strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        return json_safe(value.item())
    return value



# --- analytic string gains ---------------------------------------------------------------


def analytic_gains(policy: Any, tau: np.ndarray, h: np.ndarray, omegas: np.ndarray) -> dict[str, np.ndarray] | None:
    """The policy's own closed-form string gains on this platoon
    (:meth:`baselines.policy.BaselinePolicy.analytic_string_gain`: worst pair i >= 3
    of |A_i/A_{i-1}| and |U_i/U_{i-1}|), or None: a policy without that method
    (a learned one), or a baseline for which no closed form applies."""
    method = getattr(policy, "analytic_string_gain", None)
    return method(omegas, tau, h) if method is not None else None


def _analytic_curves(responses: dict, policies: dict, quantity: str, fine: np.ndarray) -> dict[str, np.ndarray]:
    """name + " analytic" -> the closed-form gain of every policy that has one, on the frequencies ``fine``."""
    return {f"{name} analytic": g[quantity] for name, response in responses.items()
            if (g := analytic_gains(policies[name], response.tau, response.h, fine))}


def _fine_omegas(responses: dict) -> np.ndarray:
    first = next(iter(responses.values()))
    lo, hi = float(np.min(first.omegas)), float(np.max(first.omegas))
    return np.geomspace(lo / 1.5, hi * 1.5, 200)


def _string_gain_figure(path: Path, sweep: str, quantity: str, responses: dict, names: Sequence[str],
                        curves: dict[str, np.ndarray]) -> None:
    """The string-gain figure of one sweep and quantity: ``curves`` (:func:`_analytic_curves`) and the measured
    worst pair of every response; ``names``: every policy, in the order that picks its colour and dashes."""
    first = next(iter(responses.values()))
    fine = _fine_omegas(responses)
    colours = {name: f"C{k % 10}" for k, name in enumerate(names)}
    q = quantity.upper()
    title = (f"{sweep}: |{q}_i/{q}_(i-1)|, worst pair i>=3\ntau = "
             f"{', '.join(f'{t:g}' for t in first.tau)} s; measured at dt = {first.dt:g} s (hollow: not settled)")
    figure = plot_string_gain(fine, curves or {"(no linear baseline)": np.full(fine.shape, np.nan)}, title=title)
    ax = figure.axes[0]
    dashes = {name: style for name, style in zip(names, ["-", "--", "-.", (0, (5, 1, 1, 1, 1, 1))] * 4)}
    for line in ax.get_lines():
        name = str(line.get_label()).removesuffix(" analytic")
        if name in colours:
            line.set_color(colours[name])
            line.set_linestyle(dashes[name])
    for name, response in responses.items():
        worst = response.worst(quantity)
        settled = ~(response.settling > response.settle_tolerance)
        ax.plot(response.omegas, worst, linestyle=":", marker="o", color=colours[name], label=f"{name} measured")
        if np.any(~settled):
            ax.plot(response.omegas[~settled], worst[~settled], "o", markerfacecolor="white", color=colours[name])
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_title(title, fontsize="small")
    ax.legend(loc="best", fontsize="small")
    _save_png(figure, path)


def _comparison_table(rows: list[dict], policies: Sequence[str], axis: str, levels: Sequence[str],
                      value: Callable[[list[dict]], float]) -> dict[str, dict[str, list[float]]]:
    """policy -> {"v": value of its rows at each level of ``axis``}, for the policies that have rows."""
    return {p: {"v": [value([r for r in rows if r["policy"] == p and r[axis] == lv]) for lv in levels]}
            for p in policies if any(r["policy"] == p for r in rows)}


def _comparison_figure(path: Path, table: dict, axis: str, levels: Sequence[str], ylabel: str, title: str) -> None:
    figure = plot_metric_comparison(table, "v", title=title)
    ax = figure.axes[0]
    ax.set_xticks(np.arange(len(levels)), list(levels))
    ax.set_xlabel(axis)
    ax.set_ylabel(ylabel)
    _save_png(figure, path)


#: the four panels of a time-series figure [left, bottom, width, height] (figure fractions): where the
#: constrained layout puts them for the report's cases (left edge 0.052-0.063 with the widest tick labels seen),
#: fixed, because laying them out again for every figure costs a fifth of drawing it (12 figures a report)
TIME_SERIES_PANELS = ((0.066, 0.52, 0.43, 0.435), (0.566, 0.52, 0.43, 0.435),
                      (0.066, 0.064, 0.43, 0.435), (0.566, 0.064, 0.43, 0.435))


def _time_series_figure(path: Path, traj: Any, title: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)  # a job may run before write_report makes the folder
    figure = plot_time_series(traj, title=title)
    figure.set_layout_engine("none")
    for ax, panel in zip(figure.axes, TIME_SERIES_PANELS):
        ax.set_position(panel)
    _save_png(figure, path)


def time_series_file(name: str, case_id: str) -> str:
    """The file name (in figures/) of the time-series figure of ``name`` on ``case_id``."""
    return f"timeseries_{name}_{case_id.replace('/', '_')}.png"


def submit_time_series(jobs: Jobs, out: Path | str, name: str, case_id: str, traj: Any) -> Job:
    """Queue the time-series figure of one kept episode (evaluate does as each arrives; write_report waits)."""
    return jobs.submit(_time_series_figure, Path(out) / "figures" / time_series_file(name, case_id), traj,
                       f"{name}: {case_id}")


def _case_of(case_id: str) -> Case:
    s, o, lv, n, seed = case_id.split("/")
    return Case(s, o, lv, int(n[1:]), int(seed[1:]))


def submit_animations(jobs: Jobs, suite: Any, policies: dict[str, Any], here: bool | None = None) -> dict[str, Job]:
    """Queue the animation of ``suite.gif_case`` for every policy (evaluate does so before the episodes, so that
    the worker makes them meanwhile); ``here`` (None: for a learned policy) runs it in this process, where the
    policy's model is."""
    case = _case_of(suite.gif_case)
    return {name: jobs.submit(gif_bytes, case, policy, name, suite.dt,
                              here=isinstance(policy, LearnedPolicy) if here is None else here)
            for name, policy in policies.items()}


def gif_bytes(case: Any, policy: Any, name: str, dt: float, every: int = 3, seconds: float = 10.0,
              scale: float = 0.7) -> bytes:
    """A short animation of one episode, as GIF file bytes: every ``every``-th step of the first ``seconds`` of
    simulated time, shrunk by ``scale`` to 32 colours, played at 10 fps (``every`` dt = 0.3 s per frame: 3x real
    time). Frames are quantised by Pillow's fast octree, 0.8 ms a frame where median cut takes 6 ms; the episode
    stops after its last frame (the rest of it is never drawn)."""
    from PIL import Image

    class Frames(gym.Wrapper):
        def __init__(self, env: gym.Env) -> None:
            super().__init__(env)
            self.frames: list[Any] = []
            self.k = 0

        def reset(self, **kwargs: Any):
            out = super().reset(**kwargs)
            self.frames, self.k = [self.env.render()], 0
            return out

        def step(self, action: Any):
            out = super().step(action)
            self.k += 1
            if self.k % every == 0 and self.k * dt <= seconds:
                self.frames.append(self.env.render())
            return out

    env = Frames(PlatoonEnv(**case_env_kwargs(case, dt), render_mode="rgb_array"))
    # one step past the last frame time: a later step draws nothing (k dt > seconds)
    rollout(env, policy, seed=case.seed, label=name, max_steps=int(math.floor(seconds / dt)) + 1)
    size = (int(env.frames[0].shape[1] * scale), int(env.frames[0].shape[0] * scale))
    images = [Image.fromarray(f).resize(size, Image.LANCZOS).quantize(colors=32, method=Image.Quantize.FASTOCTREE)
              for f in env.frames]
    env.close()
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:], duration=100, loop=0,
                   optimize=True)
    return buffer.getvalue()


def _write_tables(evaluation: Any, out: Path) -> None:
    keys: list[str] = []
    for r in evaluation.records:
        keys += [k for k in r if k not in keys]
    with open(out / "metrics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        for r in evaluation.records:
            writer.writerow({k: json.dumps(json_safe(v)) if isinstance(v, (list, tuple)) else
                             (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    meta = {"suite": evaluation.suite_name, "partial": evaluation.partial, "wall_time_s": evaluation.wall_time,
            "command": evaluation.command, "policies": {n: repr(p) for n, p in evaluation.policies.items()},
            "specs": evaluation.specs, "dt": evaluation.suite.dt, "n_cases": evaluation.n_cases,
            "scenarios": {name: spec.as_dict() for name, spec in SCENARIOS.items()}, "orderings": ORDERINGS,
            "limits": LIMITS, "groups": {label: ids for label, ids in _groups(evaluation)}, "nan": "null"}
    sweeps = {s: {p: r.to_dict() for p, r in by.items()} for s, by in evaluation.sweeps.items()}
    with open(out / "metrics.json", "w") as f:
        json.dump(json_safe({"meta": meta, "episodes": evaluation.records, "string_gain": sweeps}), f, indent=1)


SWEEP_COLUMNS: tuple[tuple[str, str], ...] = (
    ("policy", "policy"), ("omega", "omega [rad/s]"), ("a", "\\|A_i/A_i-1\\|"), ("a_analytic", "analytic"),
    ("u", "\\|U_i/U_i-1\\|"), ("u_analytic", "analytic"), ("settling", "settling"), ("settle", "settle time [s]"),
    ("saturation_fraction", "saturated [%]"), ("collided", "collision"),
)
SWEEP_TEXT = (
    "The leader is excited by w = A sin(omega t); after the settle time the steady-state amplitudes of a_i and u_i "
    "are fitted over whole periods (platoon_gym/frequency_response.py). Columns: the worst pair i >= 3 measured, and "
    "the analytic |Gamma(j omega)| of the linear baselines (continuous time; the sampled controllers depart by "
    "O(omega dt)). settling: relative change of the amplitudes between the two halves of the fit window; the settle "
    "time is doubled (up to the sweep's maximum) until it is <= 1e-3; a larger final value (hollow markers in the "
    "figures) means the point had not settled."
)


GROUP_TEXT = (
    "One row per case group of the suite, one column per policy. Safety: episodes that collide / episodes (bold "
    "where any did), then the minimum gap [m]. Cost: the mean over episodes of the worst follower's RMS spacing "
    "error [m] / the largest peak \\|e\\| [m]; both are measured up to a collision, so a run that collides looks "
    "cheaper than it is. n/a: the policy could not drive the group's episodes (the header lists why)."
)


def _groups(ev: Any) -> list[tuple[str, list[str]]]:
    """(label, case ids) of every case group of the evaluated suite."""
    return [(group.label, [case.id for case in group_cases(ev.suite, group)]) for group in ev.suite.groups]


def _group_section(ev: Any) -> list[str]:
    safety, cost = group_tables(ev.records, _groups(ev), list(ev.policies))
    return ["## Case groups", "", GROUP_TEXT, "", "### Safety", "", safety, "", "### Cost", "", cost, ""]


def _peak_error(rows: list[dict]) -> float:
    return max((r["spacing_error_peak_max"] for r in rows), default=np.nan)


def _collision_share(rows: list[dict]) -> float:
    return sum(r["collisions"] for r in rows) / max(1, sum(r["episodes"] for r in rows))


def _input_growth(rows: list[dict]) -> float:
    return nanmean([r["head_to_tail_u_peak"] for r in rows])


def _figures(ev: Any, out: Path, rows: list[dict], jobs: Jobs) -> tuple[list[tuple[str, str]], list[Job]]:
    """(title, file) of every figure, in report order, and the jobs that draw them."""
    suite, names, figures, queued = ev.suite, list(ev.policies), [], []
    for (name, case_id), traj in ev.trajectories.items():
        if case_id in suite.figure_cases:
            file = time_series_file(name, case_id)
            queued.append(ev.pending.get(("timeseries", name, case_id)) or submit_time_series(jobs, out, name,
                                                                                                 case_id, traj))
            figures.append((f"{name} on {case_id}", file))
    for file, axis, levels, fn, ylabel, title in (
        ("comparison_peak_error.png", "limits", suite.limits, _peak_error, "peak |e| [m] (max over cases)",
         "worst spacing error per input limit"),
        ("comparison_collisions.png", "ordering", suite.orderings, _collision_share, "share of episodes",
         "collisions per tau ordering"),
        ("comparison_input_growth.png", "ordering", suite.orderings, _input_growth, "mean head-to-tail peak-u ratio",
         "input growth along the string per ordering (> 1: grows)"),
    ):
        table = _comparison_table(rows, names, axis, levels, fn)
        if table:
            queued.append(jobs.submit(_comparison_figure, out / "figures" / file, table, axis, levels, ylabel, title))
            figures.append((title, file))
    for sweep, responses in ev.sweeps.items():
        fine = _fine_omegas(responses)
        for quantity in ("a", "u"):
            file = f"string_gain_{quantity}_{sweep}.png"
            queued.append(jobs.submit(_string_gain_figure, out / "figures" / file, sweep, quantity, responses, names,
                                      _analytic_curves(responses, ev.policies, quantity, fine)))
            figures.append((f"string gain of {quantity}, {sweep} platoon", file))
    return figures, queued


def _animations(ev: Any, out: Path, jobs: Jobs) -> list[tuple[str, str]]:
    animations = []
    (out / "gifs").mkdir(exist_ok=True)
    try:
        queued = ev.pending.get("animations") or submit_animations(jobs, ev.suite, ev.policies)
        jobs.wait(list(queued.values()))
        for name, job in queued.items():
            try:
                data = job.result()
            except Exception as exc:  # a policy that cannot drive the animated case
                ev.errors.append(f"{name}, animation: {type(exc).__name__}: {exc}")
                continue
            (out / "gifs" / f"{name}.gif").write_bytes(data)
            animations.append((name, f"{name}.gif"))
    except KeyboardInterrupt:  # still write report.md
        ev.errors.append("animations: interrupted")
    return animations


def _header(ev: Any) -> list[str]:
    suite, done, total = ev.suite, len(ev.records), ev.n_cases * len(ev.policies)
    lines = ["# Platoon evaluation report", ""]
    if ev.partial:
        lines += [f"**PARTIAL REPORT: the run was interrupted after {done} of {total} episodes"
                  f" ({len(ev.sweeps)} of {len(suite.sweeps)} frequency sweeps).** Tables hold only finished runs.", ""]
    axes = (f"scenarios {', '.join(suite.scenarios)} x orderings {', '.join(suite.orderings)} x limits "
            f"{', '.join(suite.limits)} x {', '.join(map(str, suite.n_trucks))} trucks x seeds "
            f"{', '.join(map(str, suite.seeds))}")
    if suite.groups:  # the groups' names are on the axes, but each group runs at its own lengths and seeds
        n_grouped = len({case for group in suite.groups for case in group_cases(suite, group)})
        axes += (f" (the cross product without the names its case groups use), and {len(suite.groups)} case "
                 f"group(s) of {n_grouped} cases at their own lengths and seeds (section \"Case groups\")")
    limits = "; ".join(f"{lv} u in [{v['u_min']:g}, {v['u_max']:g}] m/s^2" for lv, v in LIMITS.items()
                       if lv in suite.limits)
    lines += [f"Suite `{ev.suite_name}`: {axes}; dt = {suite.dt:g} s; {done} episodes in {ev.wall_time:.0f} s."
              + (f" Command: `{ev.command}`." if ev.command else ""), "",
              "Policies: " + "; ".join(f"`{n}` = {p!r}" for n, p in ev.policies.items()), "",
              f"Definitions (train/suites.py): {limits}. Heterogeneous orderings draw tau in "
              f"[{TAU_RANGE[0]:g}, {TAU_RANGE[1]:g}] s per truck from the seed, then sort.", ""]
    failed = [r for r in ev.records if r["status"] != "ok"]
    if failed or ev.errors:
        lines += [f"**{len(failed)} episodes and {len(ev.errors)} other runs failed** (the policy could not drive "
                  "the case, e.g. a centralised policy on another length):", ""]
        lines += [f"- {r['policy']} on {r['case']}: {r['error']}" for r in failed[:20]]
        lines += [f"- {error}" for error in ev.errors] + [""]
    return lines


def _sweep_section(ev: Any) -> list[str]:
    lines = ["## String stability in frequency", "", SWEEP_TEXT, ""]
    for sweep, responses in ev.sweeps.items():
        table = []
        for name, r in responses.items():
            analytic = analytic_gains(ev.policies[name], r.tau, r.h, r.omegas)
            worst_a, worst_u = r.worst("a"), r.worst("u")
            for k, omega in enumerate(r.omegas):
                table.append({"policy": name, "omega": float(omega), "a": float(worst_a[k]),
                              "a_analytic": float(analytic["a"][k]) if analytic else "-", "u": float(worst_u[k]),
                              "u_analytic": float(analytic["u"][k]) if analytic else "-",
                              "settling": float(r.settling[k]), "settle": float(r.settle_time[k]),
                              "saturation_fraction": float(r.saturation[k]), "collided": bool(r.collided[k])})
        first = next(iter(responses.values()))
        tau = ", ".join(f"{t:g}" for t in first.tau)
        lines += [f"### {sweep} (tau = {tau}, amplitude {first.amplitude:g} m/s^2)", "",
                  markdown_table(table, SWEEP_COLUMNS), ""]
    return lines


def write_report(evaluation: Any, out: Path | str, gifs: bool = True, jobs: Jobs | None = None) -> dict[str, Path]:
    """Write every file of the report into ``out``; returns name -> path. ``jobs``: where the figures and
    animations are drawn (:class:`train.jobs.Jobs`; None: here, one after another)."""
    if jobs is None:
        with Jobs(processes=False) as here:
            return write_report(evaluation, out, gifs, here)
    out = Path(out)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    ev, suite = evaluation, evaluation.suite
    names = list(ev.policies)
    rows = safety_rows(ev.records, names, suite.orderings, suite.limits)
    figures, drawing = _figures(ev, out, rows, jobs)  # queued first: the worker draws while the tables are written
    _write_tables(ev, out)
    animations = _animations(ev, out, jobs) if gifs and suite.gif_case and not ev.partial else []
    jobs.wait(drawing)
    for job in drawing:
        job.result()  # a figure that failed fails the report, as when drawn here
    written = {name: out / name for name in ("report.md", "metrics.csv", "metrics.json")}
    written.update({file: out / "figures" / file for _, file in figures})
    written.update({file: out / "gifs" / file for _, file in animations})

    lines = _header(ev)
    lines += ["## The thesis's question: which orderings and input limits keep each platoon safe", "",
              "Each cell aggregates every scenario, length and seed of that ordering and limit: collisions, the "
              "smallest gap, the largest follower spacing error and the largest commanded follower input.", ""]
    for name in names:
        if any(r["policy"] == name for r in rows):
            lines += [f"### {name}", "", safety_matrix(rows, name, suite.orderings, suite.limits), ""]
            lines += [f"- {text}" for text in findings(rows, ev.records, name, suite.orderings, suite.limits)] + [""]
    lines += ["### All combinations", "", markdown_table(rows, SAFETY_COLUMNS), ""]
    if suite.groups:
        lines += _group_section(ev)
    lines += ["## Summary per policy and scenario (max over orderings, limits, lengths, seeds)", ""]
    summary = []
    for name in names:
        for scenario in suite.scenarios:
            group = [r for r in finished(ev.records) if r["policy"] == name and r["scenario"] == scenario]
            if group:
                summary.append({key: aggregate(key, [r[key] for r in group]) for key, _ in SUMMARY_COLUMNS[1:]})
                summary[-1]["label"] = f"{name} / {scenario}"
    lines += [markdown_table(summary, [(k, t.replace("|", "\\|")) for k, t in SUMMARY_COLUMNS]), "",
              "(string stable: every episode; collision: any episode; min gap and return: the smallest; everything "
              "else: the largest.)", ""]
    if ev.sweeps:
        lines += _sweep_section(ev)
    lines += ["## Figures", ""] + [f"![{title}](figures/{file})" for title, file in figures] + [""]
    if animations:
        lines += [f"## Animations ({suite.gif_case})", ""] + [f"![{n}](gifs/{f})" for n, f in animations] + [""]
    lines += ["## Every episode", "", "Raw numbers: metrics.csv / metrics.json (NaN = an undefined ratio).", ""]
    for name in names:
        mine = [r for r in finished(ev.records) if r["policy"] == name]
        if mine:
            lines += [f"<details><summary>{name}: {len(mine)} episodes</summary>", "",
                      markdown_table(mine, EPISODE_COLUMNS), "", "</details>", ""]
    (out / "report.md").write_text("\n".join(lines))
    return written
