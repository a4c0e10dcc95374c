"""The recovery recipe: setup, step, checkpoint, log -- over the components of this package.

    from cachekit.recover import RecoverConfig, recover
    result = recover(RecoverConfig(cache="oft.zarr", student="student/", objective="sft+kd", steps=2000, out="run/"))

One process, or one per rank under ``torchrun`` (``torch.distributed`` is initialized from its
environment: gloo on CPUs, NCCL on GPUs; each rank reads its own partition of every epoch through
``CacheLoader`` and DistributedDataParallel averages the gradients). Data come only from the cache:
the teacher is never loaded. The run directory's layout is in :mod:`cachekit.recover.checkpoints`.
"""

from __future__ import annotations

import json
import os
import resource
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch

from ..errors import CacheExistsError, ConfigError, ResumeMismatchError
from .checkpoints import latest_checkpoint, load_checkpoint, save_checkpoint, save_final, set_rng_state, write_json
from .config import RecoverConfig, config_differences
from .lora import apply_lora, set_trainable, trainable_state
from .losses import RecoveryLoss, lambda_at
from .student import check_fit, load_student, pruning_report, teacher_digest_of

__all__ = ["Recovery", "recover"]


def _init_distributed() -> tuple[int, int, torch.device]:
    """(rank, world size, device) -- initializing torch.distributed from torchrun's environment."""
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    cuda = torch.cuda.is_available()
    device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0"))) if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if cuda else "gloo")
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), device
    return 0, 1, device


class Recovery:
    """One recovery run: :meth:`setup`, then :meth:`train_step` until done, :meth:`checkpoint`, :meth:`finish`."""

    def __init__(self, config: RecoverConfig, *, log: Callable[[str], None] | None = None,
                 storage_options: dict[str, Any] | None = None):
        self.raw, self.log_line = config, log or (lambda s: None)
        # the cache's store options stay out of config.json: they may hold credentials, and a resumed
        # run may reach the same cache another way
        self.storage_options = storage_options

    # -- setup ------------------------------------------------------------------------------------

    def setup(self) -> Recovery:
        """Check everything, build the student, optimizer and loader, and restore the last checkpoint on resume."""
        from ..dataset import CacheDataset
        from ..loader import CacheLoader

        self.raw.check()
        self.rank, self.world, self.device = _init_distributed()
        self.student = load_student(self.raw.student, self.raw.objective)
        self.student.device = self.device
        cfg = self.config = self.raw.resolve(self.student.family).model_copy(update={"world_size": self.world})
        if self.device.type == "cpu":
            torch.set_num_threads(cfg.cpu_threads)
        distill = cfg.objective == "sft+kd"
        arrays = ["inputs/", "targets/", *(["teacher/hidden"] if distill else [])]
        # the manifest, for the fit check
        probe = CacheDataset(cfg.cache, arrays=["targets/"], storage_options=self.storage_options)
        self.manifest = probe.reader.manifest
        check_fit(self.student, self.manifest, objective=cfg.objective, student_dir=cfg.student, location=cfg.cache)
        self.dataset = CacheDataset(cfg.cache, arrays=arrays, storage_options=self.storage_options)
        self.run = Path(cfg.out)
        self._prepare_run_dir()

        family, head = cfg.family, cfg.head
        if family is None or head is None:
            raise ConfigError("a recovery run needs a resolved config (RecoverConfig.resolve fills family and head)")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)  # peft on transformers 5.5
            policy = self.student.model
            self.peft = (
                None
                if cfg.full_finetune
                else apply_lora(policy, family, rank=cfg.lora_rank, alpha=cfg.lora_alpha, seed=cfg.seed)
            )
        self.policy = policy
        self.trainable = set_trainable(policy, family, lora=not cfg.full_finetune, head=head)
        if not self.trainable:
            raise ConfigError("nothing to train: --full-finetune is off, no LoRA target matched and the head is frozen")
        policy.train()
        self.loss = RecoveryLoss(self.student, distill=distill, seed=cfg.seed)
        self.module: torch.nn.Module = self.loss
        if self.world > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            self.module = DDP(self.loss, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                              find_unused_parameters=True)  # ViT blocks after the feature layer, the unused LM head...
        params = [p for p in policy.parameters() if p.requires_grad]
        self.optimizer = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.MultiStepLR(
            self.optimizer, [cfg.lr_decay_step] if cfg.lr_decay_step else [], gamma=0.1
        )
        self.loader = CacheLoader(
            self.dataset, cfg.batch_size, seed=cfg.seed, num_workers=cfg.num_workers, drop_last_batch=True
        )
        if len(self.loader) == 0:
            raise ConfigError(
                f"the cache has {len(self.dataset)} rows: not one full batch of {cfg.batch_size} per rank "
                f"({self.world} rank(s)); lower --batch-size"
            )
        self.step, self.epoch = 0, 0
        self._iter: Iterator[dict[str, torch.Tensor]] | None = None
        ckpt = latest_checkpoint(self.run) if cfg.resume else None
        if ckpt is not None:
            self._restore(ckpt)
        elif self.rank == 0 and (self.run / "log.jsonl").is_file():  # a resume with no checkpoint yet starts over
            (self.run / "log.jsonl").unlink()
        return self

    def _prepare_run_dir(self) -> None:
        cfg, saved = self.config, self.run / "config.json"
        if saved.is_file():
            if not cfg.resume:
                raise CacheExistsError(
                    f"run directory {self.run} already holds a run: pass --resume to continue it, or another --out"
                )
            diffs = config_differences(json.loads(saved.read_text()), cfg)
            if diffs:
                raise ResumeMismatchError(
                    f"cannot resume {self.run}: its config differs in {len(diffs)} field(s): {'; '.join(diffs)}"
                )
        self._barrier()  # every rank has looked before rank 0 writes
        if self.rank == 0:
            self.run.mkdir(parents=True, exist_ok=True)
            write_json(saved, cfg.model_dump(mode="json"))
        self._barrier()

    def _restore(self, ckpt: Path) -> None:
        got = load_checkpoint(ckpt)
        params = dict(self.policy.named_parameters())
        if set(got["trainable"]) != set(self.trainable):
            raise ResumeMismatchError(
                f"checkpoint {ckpt} trains other parameters than this run ({len(got['trainable'])} vs "
                f"{len(self.trainable)})"
            )
        with torch.no_grad():
            for name, value in got["trainable"].items():
                params[name].copy_(value)
        self.optimizer.load_state_dict(got["state"]["optimizer"])
        self.scheduler.load_state_dict(got["state"]["scheduler"])
        set_rng_state(got["state"]["rng"])
        self.loader.load_state_dict(got["loader"])
        self.step, self.epoch = int(got["meta"]["step"]), int(got["meta"]["epoch"])
        if self.rank == 0 and (log := self.run / "log.jsonl").is_file():  # steps after the checkpoint are redone
            kept = [ln for ln in log.read_text().splitlines() if ln and json.loads(ln)["step"] <= self.step]
            log.write_text("".join(f"{ln}\n" for ln in kept))
        self.log_line(f"resumed {self.run} at step {self.step} (epoch {self.epoch}) from {ckpt.name}")

    # -- step -------------------------------------------------------------------------------------

    def next_batch(self) -> dict[str, torch.Tensor]:
        """The next batch of this rank's partition, moving on to the next epoch when one ends."""
        while True:
            if self._iter is None:
                self.loader.set_epoch(self.epoch)
                self._iter = iter(self.loader)
            try:
                return next(self._iter)
            except StopIteration:
                self._iter, self.epoch = None, self.epoch + 1

    def train_step(self, batch: dict[str, torch.Tensor]) -> dict[str, float | None]:
        """One optimizer step on ``batch``; returns the step's loss terms (averaged over ranks), λ and lr."""
        cfg = self.config
        lam = lambda_at(self.step, float(cfg.lam or 0.0), cfg.ramp_steps)
        lr = self.optimizer.param_groups[0]["lr"]
        out = self.module(batch, lam, self.step)
        self.optimizer.zero_grad(set_to_none=True)
        out["loss"].backward()
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        terms = torch.stack(
            [
                out[k].detach().float().cpu() if out[k] is not None else torch.tensor(float("nan"))
                for k in ("loss", "task", "kd")
            ]
        )
        if self.world > 1:
            import torch.distributed as dist

            terms = terms.to(self.device)
            dist.all_reduce(terms)
            terms = terms.cpu() / self.world
        loss, task, kd = (float(v) for v in terms)
        return {"loss": loss, "task": task, "kd": None if out["kd"] is None else kd, "lambda": lam, "lr": lr}

    # -- checkpoint and log -----------------------------------------------------------------------

    def checkpoint(self) -> None:
        """Save the run's state after the current step (rank 0 writes; every rank waits for it)."""
        if self.rank == 0:
            save_checkpoint(
                self.run,
                self.step,
                self.epoch,
                trainable_state(self.policy),
                self.optimizer,
                self.scheduler,
                self.loader.state_dict(),
            )
        self._barrier()

    def write_log(self, record: dict[str, Any]) -> None:
        """Append one JSON line to ``RUN/log.jsonl`` (rank 0)."""
        if self.rank == 0:
            with open(self.run / "log.jsonl", "a") as f:
                f.write(json.dumps(record) + "\n")

    def memory(self) -> dict[str, float]:
        """Peak memory: the process's max RSS, and the GPU's peak allocation (MiB)."""
        out = {"max_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
        if self.device.type == "cuda":
            out["gpu_peak_mib"] = torch.cuda.max_memory_allocated(self.device) / 2**20
        return out

    def _barrier(self) -> None:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.barrier()

    # -- the whole run ----------------------------------------------------------------------------

    def train(self) -> dict[str, Any]:
        """Steps until ``config.steps`` (checkpointing every ``save_every`` and at the end); then :meth:`finish`."""
        from tqdm import tqdm

        cfg = self.config
        bar = tqdm(
            total=cfg.steps,
            initial=self.step,
            desc="recover",
            unit="step",
            disable=not (cfg.progress and self.rank == 0),
        )
        last: dict[str, Any] = {}
        try:
            while self.step < cfg.steps:
                batch = self.next_batch()
                t0 = time.perf_counter()
                terms = self.train_step(batch)
                dt = time.perf_counter() - t0
                rows = next(iter(batch.values())).shape[0] * self.world
                last = {
                    "step": self.step,
                    "epoch": self.epoch,
                    **terms,
                    "rows_per_s": rows / dt,
                    "step_s": dt,
                    **self.memory(),
                }
                self.write_log(last)
                bar.update(1)
                bar.set_postfix(loss=f"{terms['loss']:.4f}")
                del batch
                if (cfg.save_every and self.step % cfg.save_every == 0) or self.step == cfg.steps:
                    self.checkpoint()
        finally:
            bar.close()
        return self.finish(last)

    def finish(self, last: dict[str, Any]) -> dict[str, Any]:
        """Write the final student and ``recovery.json`` (rank 0); returns the run's summary."""
        cfg, prov = self.config, self.manifest.provenance.teacher
        provenance = {
            "format": 1,
            "cache": cfg.cache,
            "cache_fingerprint": self.manifest.fingerprint,
            "teacher": {
                "name": prov.name,
                "family": prov.family,
                "weights_digest": prov.weights_digest,
                "config_digest": prov.config_digest,
            },
            "student": {"dir": cfg.student, "teacher_digest": teacher_digest_of(cfg.student)},
            "pruning": pruning_report(cfg.student),
            "config": cfg.model_dump(mode="json"),
            "steps": self.step,
            "lora": None
            if cfg.full_finetune
            else {"rank": cfg.lora_rank, "alpha": cfg.lora_alpha, "merged": cfg.merge},
            "last": last,
        }
        final = self.run / "final"
        if self.rank == 0:
            save_final(self.student, self.peft, final, merge=cfg.merge, student_dir=cfg.student, provenance=provenance)
            write_json(self.run / "recovery.json", provenance)
        self._barrier()
        self.log_line(f"recovered {cfg.student} in {self.step} steps: final student {final}")
        return {"run": str(self.run), "final": str(final), "steps": self.step, "last": last}


def recover(config: RecoverConfig, *, log: Callable[[str], None] | None = None,
            storage_options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run (or resume) a recovery; returns ``{"run", "final", "steps", "last"}`` (the last step's log record).

    ``storage_options`` open ``config.cache`` (fsspec's for ``s3://``, cachekit's for ``http(s)://``);
    they are not written to the run directory."""
    return Recovery(config, log=log, storage_options=storage_options).setup().train()
