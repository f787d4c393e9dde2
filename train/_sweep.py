"""``cfw sweep run SWEEP.yaml``: Ray Tune with an Optuna search over the ``--set`` overrides of a registered command.

A sweep file is a :class:`SweepConfig`::

    command: tune impedance              # any registered cfw command but the sweep itself
    args: [--quick]                      # extra flags of every run (not --out, --set, --device)
    fixed: {cem_iterations: 2}           # overrides of every run
    space:                               # searched overrides (dotted config keys)
      cem_init_std: {uniform: [0.1, 0.8]}
      cem_population: {int: [24, 96], log: true}
      env.sensor.noise_std: {choice: [0.05, 0.1]}
    seeds: [0, 1]                        # every configuration runs once per seed ...
    seed_key: seed                       # ... into this config key ("" = no seed override)
    metric: per_stiffness.0.metrics.settling_time   # dotted path into each run's metrics.json
    mode: min
    aggregate: mean                      # over the seeds: mean | median | max | min
    samples: 8                           # configurations Optuna proposes

Each Tune trial is one configuration: it runs the command once per seed as a subprocess (``python -m train.cli``)
into ``OUT/runs/<config id>/seed_<s>/``, which gets the command's own ``config.yaml`` and ``metrics.json``, and reports
the aggregate of the metric. A trial asks for one GPU on CUDA (Ray sets its ``CUDA_VISIBLE_DEVICES``, the run's
``--device cuda`` is that card) or ``cpus_per_trial`` CPUs. Tune's own state lives in ``OUT/tune``.

Resumable: run the same command with the same ``--out`` again — Tune restores the experiment (unfinished trials
resume, finished ones keep their results) and a seed run whose ``metrics.json`` exists is not run again.
At the end: ``results.md`` / ``results.json`` (every configuration, per-seed values, aggregate) and the best
configuration as ``best.json`` (its overrides and value) and ``best_config.yaml`` (its first seed run's resolved
command config).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import Any

from cfw_learn import Config, atomic_write_bytes, atomic_write_json, atomic_write_text, check

from ._sweep_trial import _AGG, _CODE_ROOT, _safe, _trial, dig

log = logging.getLogger(__name__)

__all__ = ["SweepConfig", "dig", "run_sweep"]

_KINDS = ("uniform", "loguniform", "int", "choice")


@dataclasses.dataclass
class SweepConfig(Config):
    """A sweep (the module docstring shows a file).

    Attributes:
        command: the registered command every run executes, e.g. ``tune impedance``.
        args: extra command-line flags of every run (not ``--out``, ``--set``, ``--device``).
        fixed: config overrides of every run (dotted keys).
        space: searched overrides: ``{key: {uniform|loguniform|int: [lo, hi], log: bool} | {choice: [values]}}``.
        seeds: every configuration runs once per seed.
        seed_key: the config key a seed goes to (``""``: no seed override).
        metric: dotted path of the objective in a run's ``metrics.json`` (list indices allowed).
        mode: ``min`` or ``max``.
        aggregate: over the seeds: ``mean``, ``median``, ``max`` or ``min``.
        samples: configurations to try.
        max_concurrent: trials at once (0: as many as the cluster has GPUs on CUDA, CPUs on the CPU).
        cpus_per_trial: CPUs a trial asks for (on the CPU).
        search_seed: seed of the Optuna sampler.
        run_timeout_s: wall-clock limit of one run (0: none).
    """

    command: str = ""
    args: tuple[str, ...] = ()
    fixed: dict[str, Any] = dataclasses.field(default_factory=dict)
    space: dict[str, Any] = dataclasses.field(default_factory=dict)
    seeds: tuple[int, ...] = (0,)
    seed_key: str = "seed"
    metric: str = ""
    mode: str = "min"
    aggregate: str = "mean"
    samples: int = 8
    max_concurrent: int = 0
    cpus_per_trial: float = 1.0
    search_seed: int = 0
    run_timeout_s: float = 0.0

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field."""
        from ._declared import declared

        super().validate()
        names = sorted(n for n in declared() if n != "sweep run")
        check(self.command in names, "command", self.command, f"a registered command: {names}")
        bad = [a for a in self.args if a.split("=")[0] in ("--out", "--set", "--device", "--config")]
        check(not bad, "args", list(self.args), "flags other than --out/--set/--device/--config (the sweep sets them)")
        check(isinstance(self.space, dict) and len(self.space) >= 1, "space", self.space, "one or more searched keys")
        for k, v in self.space.items():
            kinds = [n for n in _KINDS if isinstance(v, dict) and n in v]
            check(len(kinds) == 1, f"space.{k}", v, f"one of {{{', '.join(_KINDS)}}}: ...")
            kind = kinds[0]
            r = v[kind]
            if kind == "choice":
                check(isinstance(r, list) and len(r) >= 1, f"space.{k}.choice", r, "a list of one or more values")
                continue
            ok = isinstance(r, list) and len(r) == 2 and all(isinstance(x, int | float) for x in r) and r[0] < r[1]
            check(ok, f"space.{k}.{kind}", r, "[lo, hi] with lo < hi")
            check(kind != "loguniform" or r[0] > 0, f"space.{k}.loguniform", r, "lo > 0")
            check(kind != "int" or all(float(x).is_integer() for x in r), f"space.{k}.int", r, "integer bounds")
            check(set(v) <= {kind, "log"}, f"space.{k}", v, f"only '{kind}' and 'log'")
        clash = sorted(set(self.space) & set(self.fixed))
        check(not clash, "fixed", clash, "keys not also in space")
        check(len(self.seeds) >= 1 and len(set(self.seeds)) == len(self.seeds), "seeds", self.seeds, "distinct seeds")
        check(bool(self.metric), "metric", self.metric, "a dotted path into metrics.json")
        check(self.mode in ("min", "max"), "mode", self.mode, "'min' or 'max'")
        check(self.aggregate in _AGG, "aggregate", self.aggregate, f"one of {sorted(_AGG)}")
        check(isinstance(self.samples, int) and self.samples >= 1, "samples", self.samples, "an int >= 1")
        check(isinstance(self.max_concurrent, int) and self.max_concurrent >= 0, "max_concurrent",
              self.max_concurrent, "an int >= 0 (0 = one per GPU / CPU)")  # fmt: skip
        check(self.cpus_per_trial > 0, "cpus_per_trial", self.cpus_per_trial, "> 0")
        check(self.run_timeout_s >= 0, "run_timeout_s", self.run_timeout_s, ">= 0 s (0 = none)")


def _param_space(space: dict[str, Any]) -> dict[str, Any]:
    from ray import tune

    out = {}
    for k, v in space.items():
        if "choice" in v:
            out[_safe(k)] = tune.choice(list(v["choice"]))
        elif "int" in v:
            lo, hi = int(v["int"][0]), int(v["int"][1])
            out[_safe(k)] = tune.lograndint(lo, hi + 1) if v.get("log") else tune.randint(lo, hi + 1)
        elif "loguniform" in v or v.get("log"):
            lo, hi = v.get("loguniform") or v["uniform"]
            out[_safe(k)] = tune.loguniform(float(lo), float(hi))
        else:
            out[_safe(k)] = tune.uniform(float(v["uniform"][0]), float(v["uniform"][1]))
    return out


def run_sweep(cfg: SweepConfig, out: Path, device: Any, address: str = "local", progress: bool = True) -> dict:
    """Run (or resume) the sweep into ``out``; returns the summary (see the module docstring)."""
    import functools

    import ray
    from ray import tune
    from ray.tune.search import ConcurrencyLimiter
    from ray.tune.search.optuna import OptunaSearch

    cfg.validate()
    out = Path(out).resolve()
    cuda = bool(getattr(device, "is_cuda", False))
    owns = not ray.is_initialized()
    if owns:
        env = {"env_vars": {"PYTHONPATH": _CODE_ROOT}}
        kw: dict[str, Any] = {"object_store_memory": 256 * 1024**2} if address == "local" else {}
        ray.init(address=address, include_dashboard=False, log_to_driver=False, runtime_env=env, **kw)
    try:
        res = ray.cluster_resources()
        per = {"gpu": 1.0, "cpu": 0.0} if cuda else {"cpu": cfg.cpus_per_trial}
        slots = int(res.get("GPU", 0)) if cuda else int(res.get("CPU", 1) // cfg.cpus_per_trial)
        if cuda and slots < 1:
            raise ValueError(f"sweep on CUDA: the Ray cluster has no GPUs ({res.get('GPU', 0)})")
        conc = cfg.max_concurrent or max(1, slots)
        spec = {**cfg.to_dict(), "command": cfg.command}
        trainable = tune.with_resources(
            functools.partial(_trial, spec=spec, root=str(out), device="cuda" if cuda else "cpu"), per
        )
        path = out / "tune"
        if tune.Tuner.can_restore(str(path)):
            log.info("sweep: resuming %s", path)
            tuner = tune.Tuner.restore(str(path), trainable=trainable, resume_errored=True)
        else:
            search = ConcurrencyLimiter(OptunaSearch(seed=cfg.search_seed), max_concurrent=conc)
            tuner = tune.Tuner(
                trainable,
                param_space=_param_space(cfg.space),
                tune_config=tune.TuneConfig(
                    search_alg=search,
                    metric="objective",
                    mode=cfg.mode,
                    num_samples=cfg.samples,
                    max_concurrent_trials=conc,
                ),
                run_config=tune.RunConfig(name="tune", storage_path=str(out), verbose=1 if progress else 0),
            )
        t0 = time.perf_counter()
        grid = tuner.fit()
        wall = time.perf_counter() - t0
    finally:
        if owns:
            ray.shutdown()
    return _summarize(cfg, grid, out, wall, conc)


def _summarize(cfg: SweepConfig, grid: Any, out: Path, wall: float, conc: int) -> dict[str, Any]:
    rows, errors = [], []
    for r in grid:
        if r.error is not None or "objective" not in (r.metrics or {}):
            errors.append(str(r.error)[-2000:])
            continue
        m = r.metrics
        rows.append({"config_id": m["config_id"], "overrides": json.loads(m["overrides"]),
                     "objective": float(m["objective"]), "values": list(m["values"])})  # fmt: skip
    if not rows:
        raise ValueError(f"sweep: no trial finished ({len(errors)} failed); first error:\n{errors[:1]}")
    rows.sort(key=lambda r: r["objective"], reverse=cfg.mode == "max")
    best = rows[0]
    best_run = out / "runs" / best["config_id"] / f"seed_{cfg.seeds[0]}"
    atomic_write_bytes(out / "best_config.yaml", (best_run / "config.yaml").read_bytes())
    summary = {"command": cfg.command, "metric": cfg.metric, "mode": cfg.mode, "aggregate": cfg.aggregate,
               "seeds": list(cfg.seeds), "trials": len(rows), "failed": len(errors), "concurrent": conc,
               "wall_s": wall, "best": best, "rows": rows}  # fmt: skip
    atomic_write_json(out / "results.json", summary)
    atomic_write_json(out / "best.json", best)
    atomic_write_text(out / "results.md", results_table(cfg, rows))
    return summary


def results_table(cfg: SweepConfig, rows: list[dict[str, Any]]) -> str:
    """Markdown: one row per configuration, best first."""
    keys = list(cfg.space)
    head = f"Sweep of `cfw {cfg.command}`: {cfg.aggregate} of `{cfg.metric}` over seeds {list(cfg.seeds)} ({cfg.mode})"
    lines = [head, "", "| rank | config | " + " | ".join(f"`{k}`" for k in keys) + " | per seed | objective |",
             "|---" * (len(keys) + 4) + "|"]  # fmt: skip
    for i, r in enumerate(rows, 1):
        vals = " | ".join(f"{r['overrides'][k]:.4g}" if isinstance(r["overrides"][k], float) else str(r["overrides"][k])
                          for k in keys)  # fmt: skip
        per = ", ".join(f"{v:.4g}" for v in r["values"])
        lines.append(f"| {i} | {r['config_id']} | {vals} | {per} | {r['objective']:.4g} |")
    return "\n".join(lines) + "\n"
