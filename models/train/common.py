"""What the trainers share: threads, seeding, resumable checkpoints, ONNX export, timing."""
from __future__ import annotations

import json
import math
import os
import random
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
MODELS_DIR = REPO / "models"
CKPT_DIR = MODELS_DIR / "checkpoints"
OPSET = 17


def torch_or_exit():
    try:
        import torch
    except ImportError:  # the unit and CI have no torch; training needs it
        raise SystemExit("models.train needs PyTorch: .venv/bin/pip install torch==2.13.0 "
                         "(CPU build)") from None
    return torch


def train_device(name: str = "auto"):
    """The torch device a run trains on: ``cpu``, ``cuda``, or ``auto`` (CUDA where there is a GPU,
    else the CPU). Checkpoints are saved so that either device resumes them."""
    torch = torch_or_exit()
    if name not in ("auto", "cpu", "cuda"):
        raise SystemExit(f"--device {name!r}: expected auto, cpu or cuda")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: torch sees no CUDA device on this machine")
    return torch.device(name)


def setup(threads: int, seed: int) -> None:
    torch = torch_or_exit()
    torch.set_num_threads(max(1, int(threads)))
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass                                    # already set in this process
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def save_checkpoint(path: str | Path, model, optim, step: int, config: dict,
                    history: list | None = None, extra: dict | None = None) -> Path:
    """model + optimiser + step + the run's config (data, seeds, hyper-parameters) + loss
    history, written atomically so a killed run never leaves a torn checkpoint."""
    torch = torch_or_exit()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {"model": model.state_dict(), "optim": optim.state_dict() if optim else None,
             "step": int(step), "config": config, "history": history or [],
             "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state()},
             "saved_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    if extra:
        state.update(extra)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    torch = torch_or_exit()
    return torch.load(path, map_location="cpu", weights_only=False)


def init_weights(path: str | Path, net) -> dict[str, Any]:
    """A fine-tune's start: ``net`` takes the checkpoint's weights (a fresh optimiser and schedule
    follow); returns the run's record of where it started."""
    st = load_checkpoint(path)
    net.load_state_dict(st["model"])
    return {"checkpoint": str(path), "step": st["step"], "version": st["config"].get("version")}


def restore_rng(state: dict) -> None:
    torch = torch_or_exit()
    rng = state.get("rng") or {}
    if "torch" in rng:
        torch.set_rng_state(rng["torch"])
    if "numpy" in rng:
        np.random.set_state(rng["numpy"])


def count_params(model) -> int:
    return int(sum(p.numel() for p in model.parameters()))


def export_onnx(model, example, path: str | Path, input_names, output_names,
                dynamic_axes=None) -> Path:
    """TorchScript-based export at opset 17 (no onnxscript / dynamo needed)."""
    torch = torch_or_exit()
    path = Path(path)
    model.eval()
    kwargs = dict(input_names=list(input_names), output_names=list(output_names),
                  opset_version=OPSET, do_constant_folding=True, dynamic_axes=dynamic_axes)
    with torch.no_grad():
        try:
            torch.onnx.export(model, example, str(path), dynamo=False, **kwargs)
        except TypeError:                         # older torch: no dynamo keyword
            torch.onnx.export(model, example, str(path), **kwargs)
    import onnx
    m = onnx.load(str(path))
    onnx.checker.check_model(m)
    return path


def add_run_arguments(ap, *, log_every: int, save_every: int) -> None:
    """The options every trainer's run takes: threads, time budget, checkpoint and log cadence,
    resuming, and scoring without training."""
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-minutes", type=float, default=None)
    ap.add_argument("--save-every", type=int, default=save_every)
    ap.add_argument("--log-every", type=int, default=log_every)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--eval-only", action="store_true")


def write_json(path: str | Path, data: dict) -> Path:
    path = Path(path)
    path.write_text(json.dumps(data, indent=1) + "\n")
    return path


class GrowingFolder:
    """A training folder the data builder may still be adding scenes to: ``changed()`` is true
    (at most every ``every`` steps) when it holds more scene files than at the last load, so a
    trainer started alongside the builder picks the new scenes up instead of waiting for it."""

    def __init__(self, folder: str | Path, every: int, per_seed: dict[int, tuple[int, int]] | None = None):
        self.folder, self.every, self.per_seed = Path(folder), every, per_seed
        self.count = self._count()

    def _count(self) -> int:
        from .data import scene_files
        return len(scene_files(self.folder, self.per_seed))

    def changed(self, step: int) -> bool:
        if not self.every or step == 0 or step % self.every:
            return False
        n = self._count()
        if n <= self.count:
            return False
        self.count = n
        return True


class TrainingRun:
    """The bookkeeping every trainer shares: one optimiser step with gradient clipping, the
    loss history, progress lines, checkpoints every ``save_every`` steps, at the end and when
    the ``--max-minutes`` budget runs out (so a later session resumes where this one stopped)."""

    def __init__(self, args, cfg: dict, ckpt: str | Path, net, opt, step: int, history: list):
        self.a, self.cfg, self.ckpt, self.net, self.opt = args, cfg, ckpt, net, opt
        self.step, self.history = step, history
        self.t0, self.s0 = time.perf_counter(), step
        self.base = cfg.get("train_seconds", 0.0)

    @property
    def running(self) -> bool:
        return self.step < self.cfg["total_steps"]

    def update(self, loss, parts: dict, clip: float) -> bool:
        """Apply ``loss``; False once the time budget is spent (the caller stops)."""
        import torch

        self.opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.net.parameters(), clip)
        self.opt.step()
        self.step += 1
        value = float(loss.detach())
        self.history.append([self.step, value])
        if self.step % self.a.log_every == 0:
            per = (time.perf_counter() - self.t0) / max(1, self.step - self.s0)
            print(f"step {self.step} loss {value:.4f} {json.dumps(parts)} {per:.2f} s/step", flush=True)
        out_of_time = bool(self.a.max_minutes) and time.perf_counter() - self.t0 > 60 * self.a.max_minutes
        if self.step % self.a.save_every == 0 or self.step == self.cfg["total_steps"] or out_of_time:
            self.save()
        if out_of_time:
            print(f"stopping at step {self.step}: --max-minutes {self.a.max_minutes} reached "
                  "(resume with --resume)")
        return not out_of_time

    def save(self) -> None:
        self.cfg["train_seconds"] = self.base + time.perf_counter() - self.t0
        save_checkpoint(self.ckpt, self.net, self.opt, self.step, self.cfg, self.history)


def resume(ckpt: Path, net, opt, cfg: dict, steps: int) -> tuple[int, list]:
    """Continue the run saved in ``ckpt``: weights, optimiser, step, loss history, the saved
    config (less the step target and thread count, which this invocation sets) and RNG states."""
    st = load_checkpoint(ckpt)
    net.load_state_dict(st["model"])
    if st.get("optim"):
        opt.load_state_dict(st["optim"])
    step = st["step"]
    cfg.update({k: v for k, v in st["config"].items() if k not in ("total_steps", "threads")})
    cfg["total_steps"] = max(steps, step)
    restore_rng(st)
    print(f"resumed {ckpt} at step {step}")
    return step, st.get("history", [])


def load_weights(path: str | Path, net) -> tuple[Any, dict]:
    """``net`` with the checkpoint's weights, in eval mode, and the checkpoint."""
    st = load_checkpoint(path)
    net.load_state_dict(st["model"])
    return net.eval(), st


def photometric(x, rng, bias: float = 0.0):
    """Per-image gain 0.7-1.3, per-channel tint 0.9-1.1, a shift up to +/-``bias`` and Gaussian
    noise of up to 0.03 on a (B, 3, H, W) batch in [0, 1]: the twin's lighting and sensors vary
    less than a real camera's, so the networks see more than the renderer gives."""
    import torch
    n = x.shape[0]
    gain = torch.from_numpy(rng.uniform(0.7, 1.3, (n, 1, 1, 1))).float()
    tint = torch.from_numpy(rng.uniform(0.9, 1.1, (n, 3, 1, 1))).float()
    shift = torch.from_numpy(rng.uniform(-bias, bias, (n, 1, 1, 1))).float()
    noise = torch.from_numpy(rng.uniform(0.0, 0.03, (n, 1, 1, 1))).float()
    return (x * gain * tint + shift + noise * torch.randn_like(x)).clamp(0, 1)


def warmup_cosine_lr(step: int, cfg: dict) -> float:
    """Linear warm-up over ``cfg["warmup"]`` steps, then cosine down to 5 % of ``cfg["lr"]``."""
    w = cfg["warmup"]
    if step < w:
        return cfg["lr"] * (step + 1) / w
    p = min(1.0, (step - w) / max(1, cfg["total_steps"] - w))
    return cfg["lr"] * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * p)))
