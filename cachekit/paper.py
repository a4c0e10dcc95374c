"""The paper in miniature: train a toy teacher, cache it, prune, recover, evaluate offline and in closed loop.

What ``./dev demo`` runs (``cachekit demo``), every stage a library call and every artefact under
one output directory::

    dataset/ heldout/        toy LeRobot datasets: training episodes (seed S) and held-out ones (seed S+1)
    teachers/init            the toy-oft (or toy-cogact) preset, seeded random weights
    teachers/vlm             (CogACT) the preset's VLM pre-trained on rendered scenes (cachekit.toy_cogact)
    caches/init.zarr         its cache of the training episodes: inputs and targets (states unused)
    teachers/dit, caches/dit.zarr  (CogACT) the VLM with its DiT trained on init.zarr's cognition features; its cache
    runs/teacher/            the teacher trained by recovery's SFT, full fine-tuning, from that cache (init.zarr;
                             CogACT: dit.zarr, at a low rate); runs/teacher/final is the teacher of everything below
    caches/teacher.zarr      the trained teacher's cache (verified, then recomputed bitwise)
    caches/heldout.zarr      its cache of the held-out episodes (offline evaluation)
    students/C-R             pruned at nominal ratio R by criterion C (action-taylor, magnitude)
    runs/C-R-OBJ-sK/         recovery of each student by OBJ (sft, sft+kd) with seed K
    rollouts/NAME.{json,csv} closed-loop outcomes, all models on the same seeded episodes
    results.json results.md success.png timings.json

The table is the paper's grid: for each criterion and nominal ratio, the effective reduction of the
backbone and closed-loop success of the pruned student without recovery, after SFT and after
SFT+KD (mean over recovery seeds), and the difference SFT+KD - SFT with stars when McNemar's exact
test finds it significant in every seed (each seed tested separately, as the paper does).

Statistics of the toy dataset: lerobot 0.6.1 aggregates per-episode quantiles by averaging them, so
its ``q01``/``q99`` of the toy actions are about +-0.04 where the actions reach +-0.1 (and the end
effector's x spans [-0.28, 0.43] where it reaches +-0.9): BOUNDS_Q99 would clip most targets and
most positions. The demo rewrites ``meta/stats.json``'s q01/q99 of ``action`` and
``observation.state`` as quantiles over all frames (what OpenVLA's dataset statistics are) before
building; the world, the expert and the task are untouched.

The CogACT family (``--family cogact``) reads no proprio, so its toy teacher sees the toy world's
goal view (``observation.images.goal_image``, built and rolled out as its primary camera) and is made
as upstream's is, at toy scale: a VLM pre-trained first, then the DiT on the frozen VLM's cached
features, then both jointly at a low rate (:mod:`cachekit.toy_cogact`).

Determinism: everything derives from ``seed``; the CPU runs one intra-op thread (as builds do), so
a rerun gives identical caches, students, outcomes and tables (wall times aside).
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, cast

import numpy as np
from pydantic import Field, field_validator, model_validator

from .options import Options

if TYPE_CHECKING:
    from .teachers.prismatic import PrismaticTeacher

__all__ = ["PaperOptions", "pool_quantiles", "run_paper"]


class PaperOptions(Options):
    """The size of the miniature paper (defaults: the ``./dev demo`` run, see docs/performance.md for
    its time). Construction checks every field at once (ConfigError naming each ``--flag``)."""

    _flag_names = True

    out: str = "demo-out"
    family: Literal["oft", "cogact"] = "oft"
    seed: int = 0
    episodes: int = Field(48, ge=1)  #: training episodes of the toy dataset
    heldout_episodes: int = Field(8, ge=1)  #: held-out episodes (offline evaluation)
    #: SFT steps of the whole teacher, full fine-tuning (None: the family's; OFT: 2000, from the random init;
    #: CogACT: 500, the joint stage after its VLM pre-training and DiT training)
    teacher_steps: int | None = Field(None, ge=1)
    #: that SFT's rate (None: the family's; OFT 1e-3; CogACT 3e-5, low as upstream's joint rate of 2e-5)
    teacher_lr: float | None = Field(None, gt=0)
    #: CogACT: pre-training steps of the toy VLM on rendered scenes (cachekit.toy_cogact.pretrain_vlm)
    vlm_steps: int = Field(6000, ge=1)
    #: CogACT: steps training the DiT on the VLM's cached cognition features (cachekit.toy_cogact.train_action_head)
    dit_steps: int = Field(2000, ge=1)
    batch_size: int = Field(8, ge=1)
    ratios: tuple[float, ...] = Field((0.3, 0.6, 0.9), min_length=1)
    criteria: tuple[str, ...] = Field(("action-taylor", "magnitude"), min_length=1)
    recovery_seeds: tuple[int, ...] = Field((0,), min_length=1)
    recovery_steps: int = Field(150, ge=1)
    recovery_lr: float = 5e-4
    calib: int = Field(128, ge=1)  #: calibration rows for the Taylor criterion
    rollout_episodes: int = Field(12, ge=1)  #: initial states of the closed-loop evaluation
    variants: int = Field(2, ge=1)  #: target colours per initial state (clusters)
    max_steps: int | None = None  #: episode cap (None: the toy world's 60)
    fresh: bool = False
    progress: bool = True
    verify: bool = True  #: verify + recompute the teacher cache bitwise (the original demo's check)
    #: processes for the recovery runs, evaluations and rollouts (2: this machine's cores; 1: in this process)
    workers: int = Field(2, ge=1)

    @model_validator(mode="after")
    def _family_defaults(self) -> PaperOptions:
        if self.teacher_steps is None:
            self.teacher_steps = {"oft": 2000, "cogact": 500}[self.family]
        if self.teacher_lr is None:
            self.teacher_lr = {"oft": 1e-3, "cogact": 3e-5}[self.family]
        return self

    @field_validator("ratios")
    @classmethod
    def _fractions(cls, ratios: tuple[float, ...]) -> tuple[float, ...]:
        if any(not 0 < r < 1 for r in ratios):
            raise ValueError(f"--ratios must lie in (0, 1), got {ratios}")
        return ratios


def pool_quantiles(
    root: Path, keys: tuple[str, ...] = ("action", "observation.state")
) -> dict[str, dict[str, list[float]]]:
    """Rewrite ``meta/stats.json``'s q01/q99 of ``keys`` as quantiles over all frames; returns the new values."""
    from .toy import load_toy_dataset

    table = load_toy_dataset(root).hf_dataset.data
    path = root / "meta" / "stats.json"
    stats = json.loads(path.read_text())
    out = {}
    for k in keys:
        v = np.asarray(table.column(k).combine_chunks().flatten(), np.float64).reshape(len(table), -1)
        stats[k]["q01"] = np.quantile(v, 0.01, axis=0).tolist()
        stats[k]["q99"] = np.quantile(v, 0.99, axis=0).tolist()
        out[k] = {"q01": stats[k]["q01"], "q99": stats[k]["q99"]}
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(stats, indent=4))
    tmp.replace(path)
    return out


class _Stages:
    """Wall time per stage (``timings.json``) and the stage headers printed as the pipeline goes."""

    def __init__(self, log: Callable[[str], None]):
        self.log = log
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        self.log(f"\n== {name}")
        t0 = time.perf_counter()
        yield
        self.seconds[name] = round(self.seconds.get(name, 0.0) + time.perf_counter() - t0, 2)


#: Camera role -> toy dataset key per family, where it is not the default (CogACT sees the goal view).
_BUILD_CAMERAS = {"oft": {}, "cogact": {"primary": "observation.images.goal_image"}}


def _dataset(root: Path, episodes: int, seed: int, goal_camera: bool = False) -> Path:
    from .toy import make_toy_dataset

    if not (root / "meta" / "info.json").exists():
        shutil.rmtree(root, ignore_errors=True)  # an interrupted earlier generation
        make_toy_dataset(root, episodes=episodes, seed=seed, goal_camera=goal_camera)
        pool_quantiles(root)
    return root


def _build(dataset: Path, teacher: Path, out: Path, batch_size: int, cameras: dict[str, str] | None = None) -> Path:
    from .build import BuildOptions, build

    build(
        BuildOptions(
            dataset=str(dataset),
            teacher=str(teacher),
            out=str(out),
            key_overrides=cameras or {},
            resume=True,
            shard_rows=64,
            num_workers=0,
            batch_size=batch_size,
            progress=False,
        )
    )
    return out


def _recover(
    cache: Path,
    student: Path,
    objective: str,
    out: Path,
    *,
    steps: int,
    lr: float,
    batch_size: int,
    seed: int,
    full: bool,
    progress: bool,
    head: Literal["train", "freeze"] | None = None,
) -> Path:
    """One recovery run into ``out`` (reused when its final student exists); ``head`` None: the family's default."""
    from .recover import RecoverConfig, recover

    final = out / "final"
    if not (final / "config.json").exists():
        shutil.rmtree(out, ignore_errors=True)
        recover(
            RecoverConfig(
                cache=str(cache),
                student=str(student),
                objective=objective,
                out=str(out),
                steps=steps,
                lr=lr,
                batch_size=batch_size,
                seed=seed,
                full_finetune=full,
                head=head,
                merge=True,
                progress=progress,
            ),
            log=lambda s: None,
        )
    return final


def _cogact_teacher(data: Path, init: Path, out: Path, o: PaperOptions) -> Path:
    """The CogACT toy teacher in three stages (:mod:`cachekit.toy_cogact`): the preset's VLM pre-trained on
    rendered scenes (``teachers/vlm``); the DiT trained on its cache's cognition features (``teachers/dit``);
    then the whole model jointly by recovery's SFT at a low rate from the DiT's cache (``runs/teacher``)."""
    from .teachers import load_teacher, save_teacher
    from .toy_cogact import pretrain_vlm, train_action_head

    vlm, dit, cameras = out / "teachers" / "vlm", out / "teachers" / "dit", _BUILD_CAMERAS["cogact"]
    if not (vlm / "config.json").exists():
        t = cast("PrismaticTeacher", load_teacher(str(init)))
        pretrain_vlm(t, steps=o.vlm_steps, seed=o.seed)
        save_teacher(t, vlm, overwrite=True)
    if not (dit / "config.json").exists():
        cache = _build(data, vlm, out / "caches" / "init.zarr", o.batch_size, cameras)
        t = cast("PrismaticTeacher", load_teacher(str(vlm)))
        train_action_head(t, str(cache), steps=o.dit_steps, batch_size=o.batch_size, seed=o.seed)
        save_teacher(t, dit, overwrite=True)
    dit_cache = _build(data, dit, out / "caches" / "dit.zarr", o.batch_size, cameras)
    return _recover(dit_cache, dit, "sft", out / "runs" / "teacher", steps=cast(int, o.teacher_steps),
                    lr=cast(float, o.teacher_lr), batch_size=o.batch_size, seed=o.seed, full=True,
                    progress=o.progress, head="train")


def _map(pool: Any, jobs: dict[Any, Callable[[], Any]]) -> dict[Any, Any]:
    """Run every job (a picklable ``functools.partial``), on ``pool``'s processes when given (one CPU
    thread each, as in the demo's own process: the same numbers in any process); results in job order."""
    if pool is None:
        return {key: job() for key, job in jobs.items()}
    futures = {key: pool.submit(_one_thread, job) for key, job in jobs.items()}
    return {key: f.result() for key, f in futures.items()}


def _one_thread(job: Callable[[], Any]) -> Any:
    import torch

    torch.set_num_threads(1)
    return job()


@contextmanager
def _processes(o: PaperOptions) -> Iterator[Any]:
    """``o.workers`` spawned processes shared by the recovery, evaluation and rollout stages (None: this one)."""
    if o.workers <= 1:
        yield None
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=o.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        yield pool


def _evaluate(heldout: Path, model: Path) -> dict[str, Any]:
    from .recover.evaluate import evaluate

    return evaluate(str(heldout), str(model))


def _rollout(model: str, cache: Path, out: Path, o: PaperOptions) -> Any:
    from .loop.policy import load_policy
    from .loop.rollout import build_cameras, read_outcomes, rollout, write_outcomes

    if (out.with_suffix(".json")).exists():
        return read_outcomes(out.with_suffix(".json"))
    cameras = build_cameras("toy", str(cache))  # the cameras the cache's build mapped, as `cachekit rollout` does
    rep = rollout(load_policy(model, stats=str(cache), device="cpu", cameras=cameras), episodes=o.rollout_episodes,
                  variants=o.variants,
                  seed=o.seed + 1000, max_steps=o.max_steps, progress=o.progress)
    write_outcomes(rep, out)
    return rep.outcomes


def _rate(outcomes: list[Any]) -> float:
    return sum(x.success for x in outcomes) / len(outcomes)


def run_paper(o: PaperOptions, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the whole pipeline (see the module docstring); returns ``results.json``'s content."""
    import torch

    from .info import cache_info, format_info
    from .loop.stats import compare
    from .prune.run import PruneOptions, prune
    from .recompute import recompute
    from .teachers import load_teacher, save_teacher
    from .verify import verify

    torch.set_num_threads(1)
    out = Path(o.out)
    if o.fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    stage = _Stages(log)
    preset = f"toy-{o.family}"

    cameras = _BUILD_CAMERAS[o.family]
    with stage("toy datasets (lerobot writer), pooled q01/q99"):
        data = _dataset(out / "dataset", o.episodes, o.seed, bool(cameras))
        held = _dataset(out / "heldout", o.heldout_episodes, o.seed + 1, bool(cameras))
    how = ("VLM pre-trained on rendered scenes -> DiT from its cached cognition features -> joint SFT, low rate"
           if o.family == "cogact" else "cache of inputs and targets -> SFT, full fine-tuning")
    with stage(f"teacher: {preset} preset -> {how}"):
        init = out / "teachers" / "init"
        if not (init / "config.json").exists():
            save_teacher(cast("PrismaticTeacher", load_teacher(preset)), init, overwrite=True)  # a transformer preset
        if o.family == "cogact":
            trained = _cogact_teacher(data, init, out, o)
        else:
            init_cache = _build(data, init, out / "caches" / "init.zarr", o.batch_size)
            # the head trains too: a teacher learns from its random init
            trained = _recover(init_cache, init, "sft", out / "runs" / "teacher", steps=cast(int, o.teacher_steps),
                               lr=cast(float, o.teacher_lr), batch_size=o.batch_size, seed=o.seed, full=True,
                               progress=o.progress, head="train")
    with stage("teacher cache: build, verify, recompute bitwise"):
        cache = _build(data, trained, out / "caches" / "teacher.zarr", o.batch_size, cameras)
        heldout = _build(held, trained, out / "caches" / "heldout.zarr", o.batch_size, cameras)
        checks: dict[str, bool | str | None] = {"verify": True, "recompute": True}
        if o.verify:
            rep = verify(str(cache))
            again = recompute(str(cache), str(trained))
            checks = {"verify": rep.ok, "recompute": again.ok, "fingerprint": rep.recomputed_fingerprint}
            log(
                f"verify {'OK' if rep.ok else 'FAILED'}; recompute "
                + ", ".join(f"{r.array}: {r.differing} of {r.elements} differ" for r in again.arrays)
            )
        log(format_info(cache_info(str(cache))))
    from .reader import CacheReader

    calib = min(o.calib, CacheReader(str(cache)).rows)
    students: dict[tuple[str, float], dict[str, Any]] = {}
    with stage(f"prune: {', '.join(o.criteria)} at nominal {', '.join(f'{r:.0%}' for r in o.ratios)}"):
        for c in o.criteria:
            for r in o.ratios:
                d = out / "students" / f"{c}-{round(100 * r)}"
                if not (d / "config.json").exists():
                    shutil.rmtree(d, ignore_errors=True)
                    prune(
                        PruneOptions(
                            teacher=str(trained),
                            cache=str(cache),
                            ratios=[r],
                            criterion=c,
                            calib=calib,
                            seed=o.seed,
                            out=str(d),
                            progress=False,
                        )
                    )
                rec = json.loads((d / "pruning.json").read_text())
                students[(c, r)] = {"dir": d, "effective": rec["effective_reduction"]}
                log(f"{c} {r:.0%}: effective reduction {rec['effective_reduction']:.1%}")
    with _processes(o) as pool:  # independent runs and measurements, each seeded: the same results in any process
        seeds = list(o.recovery_seeds)
        with stage(f"recover: sft and sft+kd, {o.recovery_steps} steps, seeds {seeds}, {o.workers} process(es)"):
            kw: dict[str, Any] = dict(steps=o.recovery_steps, lr=o.recovery_lr, batch_size=o.batch_size, full=False,
                                      progress=o.progress and pool is None)  # no bars from other processes
            jobs: dict[Any, Callable[[], Any]] = {}
            for (c, r), s in students.items():
                for obj in ("sft", "sft+kd"):
                    for k in seeds:
                        run = out / "runs" / f"{c}-{round(100 * r)}-{obj}-s{k}"
                        jobs[((c, r), obj, k)] = partial(_recover, cache, s["dir"], obj, run, seed=k, **kw)
            finals = _map(pool, jobs)
            for (c, r), s in students.items():
                s["runs"] = {(obj, k): finals[((c, r), obj, k)] for obj in ("sft", "sft+kd") for k in o.recovery_seeds}
        models: dict[str, str] = {"teacher": str(trained)}
        for (c, r), s in students.items():
            key = f"{c}-{round(100 * r)}"
            models[key] = str(s["dir"])
            models.update({f"{key}-{obj}-s{k}": str(final) for (obj, k), final in s["runs"].items()})
        with stage("offline evaluation on held-out episodes"):
            offline = _map(pool, {name: partial(_evaluate, heldout, Path(m)) for name, m in models.items()})
        with stage(f"closed loop: {o.rollout_episodes} initial states x {o.variants} variants per model, paired"):
            roll = out / "rollouts"
            quiet = o if pool is None else o.model_copy(update={"progress": False})  # no bars from other processes
            outcomes = _map(pool, {name: partial(_rollout, m, cache, roll / name, quiet)
                                   for name, m in {"expert": "expert", **models}.items()})
            expert, teacher = outcomes.pop("expert"), outcomes.pop("teacher")
    with stage("table and plot"):
        rows = []
        for (c, r), s in students.items():
            key = f"{c}-{round(100 * r)}"
            row = {"criterion": c, "nominal": r, "effective": s["effective"], "none": _rate(outcomes[key])}
            for obj in ("sft", "sft+kd"):
                row[obj] = float(np.mean([_rate(outcomes[f"{key}-{obj}-s{k}"]) for k in o.recovery_seeds]))
            tests = [
                compare(
                    outcomes[f"{key}-sft-s{k}"],
                    outcomes[f"{key}-sft+kd-s{k}"],
                    clustered=o.variants > 1 and o.rollout_episodes > 1,
                )
                for k in o.recovery_seeds
            ]
            row["delta"] = row["sft+kd"] - row["sft"]
            row["p_per_seed"] = [t.p for t in tests]
            row["significant"] = all(t.p < 0.05 for t in tests)
            row["vs_teacher_p"] = {
                obj: [compare(teacher, outcomes[f"{key}-{obj}-s{k}"]).p_mcnemar for k in o.recovery_seeds]
                for obj in ("sft", "sft+kd")
            }
            row["hidden_mse"] = {
                obj: float(np.mean([offline[f"{key}-{obj}-s{k}"]["hidden_mse"] for k in o.recovery_seeds]))
                for obj in ("sft", "sft+kd")
            } | {"none": offline[key]["hidden_mse"]}
            row["action_l1"] = {
                obj: float(
                    np.mean(
                        [
                            offline[f"{key}-{obj}-s{k}"]["model_vs_targets"]["action_l1_normalized"]
                            for k in o.recovery_seeds
                        ]
                    )
                )
                for obj in ("sft", "sft+kd")
            } | {"none": offline[key]["model_vs_targets"]["action_l1_normalized"]}
            rows.append(row)
        results = {
            "options": {k: list(v) if isinstance(v, tuple) else v for k, v in o.model_dump().items()},
            "checks": checks,
            "expert_success": _rate(expert),
            "teacher_success": _rate(teacher),
            "teacher_offline": {"action_l1": offline["teacher"]["model_vs_targets"]["action_l1_normalized"]},
            "rows": rows,
            "timings_s": stage.seconds,
        }
        (out / "results.json").write_text(json.dumps(results, indent=1, default=str) + "\n")
        (out / "results.md").write_text(format_table(results) + "\n")
        plot(results, out / "success.png")
        log(format_table(results))
    (out / "timings.json").write_text(json.dumps(stage.seconds, indent=1) + "\n")
    results["timings_s"] = stage.seconds
    (out / "results.json").write_text(json.dumps(results, indent=1, default=str) + "\n")
    log(f"\nstage times (s): {stage.seconds}\npaper in miniature: {out}/results.md, {out}/success.png")
    return results


def _stars(p: float) -> str:
    from .loop.stats import stars

    return stars(p)


def format_table(results: dict[str, Any]) -> str:
    """The paper's grid as Markdown (closed-loop success, %; held-out hidden-state MSE to the teacher)."""
    o = results["options"]
    how = (f"VLM pre-trained {o.get('vlm_steps')} steps, DiT {o.get('dit_steps')} on its cache, "
           f"{o['teacher_steps']} joint SFT steps" if o["family"] == "cogact" else f"{o['teacher_steps']} SFT steps")
    lines = [
        f"Closed-loop success on {o['rollout_episodes']} x {o['variants']} paired toy episodes: scripted expert "
        f"{100 * results['expert_success']:.0f}%, teacher {100 * results['teacher_success']:.0f}% "
        f"(toy-{o['family']}, {how}). Recovery: {o['recovery_steps']} steps, "
        f"seeds {o['recovery_seeds']}; Δ = SFT+KD − SFT, stars when McNemar's exact test agrees in every seed.",
        "",
        "| criterion | nominal | effective | none | SFT | SFT+KD | Δ | hidden MSE none / SFT / SFT+KD |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in results["rows"]:
        star = _stars(max(r["p_per_seed"])) if r["significant"] else ""
        h = r["hidden_mse"]
        lines.append(
            f"| {r['criterion']} | {100 * r['nominal']:.0f}% | {100 * r['effective']:.1f}% | {100 * r['none']:.0f} | "
            f"{100 * r['sft']:.0f} | {100 * r['sft+kd']:.0f} | {100 * r['delta']:+.0f}{star} | "
            f"{h['none']:.3g} / {h['sft']:.3g} / {h['sft+kd']:.3g} |"
        )
    return "\n".join(lines)


def plot(results: dict[str, Any], path: Path) -> Path:
    """Success against effective reduction (one line per criterion and recovery), teacher and expert as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    styles = {"none": ("tab:gray", ":"), "sft": ("tab:blue", "--"), "sft+kd": ("tab:red", "-")}
    markers = ["o", "s", "^", "D"]
    crits = list(dict.fromkeys(r["criterion"] for r in results["rows"]))
    for ci, c in enumerate(crits):
        rows = sorted((r for r in results["rows"] if r["criterion"] == c), key=lambda r: r["effective"])
        x = [100 * r["effective"] for r in rows]
        for obj, (colour, ls) in styles.items():
            ax.plot(x, [100 * r[obj] for r in rows], color=colour, linestyle=ls, marker=markers[ci % 4],
                    label=f"{c}, {'no recovery' if obj == 'none' else obj.upper()}")
    ax.axhline(100 * results["teacher_success"], color="black", linewidth=1.2, label="teacher")
    ax.axhline(
        100 * results["expert_success"], color="tab:green", linewidth=0.8, linestyle="-.", label="scripted expert"
    )
    ax.set_xlabel("effective backbone reduction (%)")
    ax.set_ylabel("closed-loop success (%)")
    ax.set_ylim(-3, 103)
    ax.set_xlim(0, 100)
    ax.set_title(f"toy-{results['options']['family']}: success after pruning and recovery")
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
    return path
