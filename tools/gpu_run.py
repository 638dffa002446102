"""One prepared GPU run (issue 30; docs/gpu_run.md): the CUDA tests, the paper's timing and
the default model trained on a GPU, in one command that writes everything to $OUT.

    OUT=DIR bash tools/gpu_run.sh              # one H100/H200, 16 cores: within Plan.budget_s
    OUT=DIR bash tools/gpu_run.sh --dry-run    # the same steps on a CPU at toy sizes
    OUT=DIR bash tools/gpu_run.sh --only timing,train,evaluate   # some steps again

Each step runs as a child process with its own time budget: a step that fails or runs out
of time is recorded with its error and the log's tail, and the others go on.
  backend     the checkout's backend on this Python (PYTHONPATH, nothing installed); its
              package versions against .venv's pins; one reconstruction on the device
  gsplat      the carried gsplat wheel (.whl/gsplat-*.whl) installed into the work folder,
              its CUDA JIT build timed, then tests/test_cuda.py -k gsplat and
              tests/test_gsplat_reference.py (in the background, beside the next steps)
  cuda_tests  tests/test_cuda.py -k network: the full-size network on CUDA against the CPU
  timing      benchmarks/bench_official_speed.py: the full-size network with the seeded
              weights at 2, 8, 32 and 100 views, 518x280, bf16; time and peak GPU memory
  datagen     the default model's data, ray-cast on the cores (in the background from the start)
  train       the compact preset on the GPU for a fixed wall time, from the bundled model;
              the weights go to $OUT in float16 (tools/bundle_default_model.py --fp16)
  evaluate    benchmarks/bench_quality.py's protocol on the held-out scenes: the new model and
              the bundled one (`yonosplat eval`, both on the device), copying the nearest
              frame and SIFT
$OUT receives gpu_run.json (everything measured), gpu_run.md (the tables), gpu_run.log (every
step's log), model.safetensors + model.json (the trained model), train_val.png (its last
validation grid) and train_loss.png (its loss curve, where matplotlib is installed).
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import importlib.metadata
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import threading
import time
import xml.etree.ElementTree as ElementTree
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STEPS = ("backend", "gsplat", "cuda_tests", "timing", "datagen", "train", "evaluate")
BACKGROUND = ("datagen", "gsplat")  # started first, waited for when needed
GSPLAT_WHEELS = ".whl/gsplat-*.whl"
BUNDLED = ROOT / "backend" / "yonosplat" / "weights" / "default.safetensors"
PAPER_100_VIEWS = "2.69 s for 100 views on a GH200 (the paper)"
LOG_TAIL_BYTES = 1_500_000  # per step in gpu_run.log (8 files of 16 MiB come back)


@dataclasses.dataclass
class Plan:
    """Sizes and time budgets (seconds from the start) of a run; --dry-run's are toy sizes."""

    dry_run: bool = False
    device: str = "cuda"
    budget_s: float = 540.0  # the whole run, in seconds (the limit)
    end_margin_s: float = 15.0  # kept for writing the results
    timeouts: dict = dataclasses.field(default_factory=lambda: {
        "backend": 60, "gsplat": 420, "cuda_tests": 150, "timing": 150, "datagen": 240, "evaluate": 130})
    gsplat_build_timeout_s: float = 300.0
    max_jobs: int = 8  # nvcc jobs of the gsplat build (the data generation has the other cores)
    timing_preset: str = "official"
    timing_views: tuple = (2, 8, 32, 100)
    timing_size: str = "518x280"
    timing_repeats: int = 3
    timing_precision: str = "bf16"
    dtype: str = "auto"  # of the smoke reconstruction, training and evaluation (bench_quality.py's choice)
    # the default model's data (tools/train_default_model.sh): name, scenes, seed, test fraction
    data: tuple = (("data", 240, 0, 0.1), ("data_extra", 144, 1, 0.0))
    frames: int = 24
    data_size: int = 224
    datagen_workers: int = 8  # the other cores build gsplat meanwhile
    preset: str = "compact"
    init: str | None = str(BUNDLED)  # continue from the bundled model (None: a fresh preset)
    train_size: str = "224x224"
    batch_size: int = 4
    min_views: int = 2
    max_views: int = 5
    targets: int = 2
    min_gap: int = 8
    lr: float = 3e-4
    warmup: int = 50
    depth_weight: float = 0.1
    loader_workers: int = 6
    smoke_preset: str | None = None  # the backend step's reconstruction: the bundled model (None) or this preset
    current_model: str = str(BUNDLED)  # what the new model is evaluated against
    train_seconds: float = 240.0  # the training loop's wall time, at most
    calibration_s: float = 30.0  # first stretch, from which the step rate and so the schedule's length follow
    eval_reserve_s: float = 120.0  # training ends this long before the end of the budget
    eval_views: int = 5
    eval_targets: int = 4
    align_steps: int = 100
    eval_limit: int | None = None

    @classmethod
    def toy(cls) -> "Plan":
        return cls(dry_run=True, device="cpu", budget_s=240.0, end_margin_s=5.0,
                   timeouts={"backend": 60, "gsplat": 90, "cuda_tests": 90, "timing": 60, "datagen": 60,
                             "evaluate": 90},
                   gsplat_build_timeout_s=30.0, max_jobs=2, timing_preset="tiny", timing_views=(2,),
                   timing_size="56x28", timing_repeats=1, timing_precision="fp32", dtype="fp32",
                   data=(("data", 3, 0, 0.34),), frames=9, data_size=28, datagen_workers=1, preset="tiny",
                   init=None, train_size="28x28", batch_size=1, max_views=3, min_gap=2, warmup=2, loader_workers=0,
                   train_seconds=6.0, calibration_s=2.0, eval_reserve_s=60.0, align_steps=2, eval_limit=1,
                   smoke_preset="tiny", current_model="")


# ------------------------------------------------------------------ the driver

class Run:
    def __init__(self, plan: Plan, out: Path, work: Path):
        self.plan, self.out, self.work = plan, out, work
        self.start = time.time()
        self.results: dict = {"issue": 30, "dry_run": plan.dry_run, "started_utc": _utc(self.start),
                              "host": platform.node(), "plan": dataclasses.asdict(plan), "steps": {}}
        self.running: dict[str, tuple[subprocess.Popen, float, float, threading.Thread, list]] = {}
        for folder in (out, work, work / "logs", work / "results"):
            folder.mkdir(parents=True, exist_ok=True)
        for stale in (*(work / "results").glob("*.json"), *(work / "logs").glob("*.log")):
            stale.unlink()
        _write_json(work / "plan.json", dataclasses.asdict(plan))  # the children read it

    def at(self, seconds: float) -> float:
        """The absolute time `seconds` after the start."""
        return self.start + seconds

    @property
    def end(self) -> float:
        return self.at(self.plan.budget_s - self.plan.end_margin_s)

    def launch(self, step: str, timeout: float, extra: list[str] | None = None) -> None:
        deadline = min(time.time() + timeout, self.end)
        log = open(self.work / "logs" / f"{step}.log", "w")
        command = [sys.executable, "-u", str(Path(__file__).resolve()), "--child", step, "--work", str(self.work),
                   "--out", str(self.out), "--deadline", f"{deadline:.3f}"]
        process = subprocess.Popen(command + (extra or []), stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                                   env=child_env(), start_new_session=True)
        log.close()
        ended: list[float] = []  # when the child ended (a background step is waited for later)
        watcher = threading.Thread(target=lambda: (process.wait(), ended.append(time.time())), daemon=True)
        watcher.start()
        self.running[step] = (process, time.time(), deadline, watcher, ended)
        self.results["steps"][step] = {"status": "running", "started_s": round(time.time() - self.start, 1)}
        self.save()

    def wait(self, step: str) -> dict:
        if step not in self.running:
            return self.results["steps"].get(step, {})
        process, started, deadline, watcher, ended = self.running.pop(step)
        watcher.join(timeout=max(1.0, deadline - time.time()))
        if watcher.is_alive():
            _kill_group(process)
            watcher.join()
            code, status = None, "timed out"
        else:
            code = process.returncode
            status = "ok" if code == 0 else "failed"
        entry = {"status": status, "exit_code": code, "seconds": round(ended[-1] - started, 1),
                 "started_s": round(started - self.start, 1)}
        result_file = self.work / "results" / f"{step}.json"
        if result_file.is_file():
            entry.update(json.loads(result_file.read_text()))
        if status != "ok":
            entry["error"] = entry.get("error") or _tail(self.work / "logs" / f"{step}.log", 1500)
        self.results["steps"][step] = entry
        self.save()
        print(f"[{time.time() - self.start:6.1f} s] {step}: {status}"
              + (f" ({entry.get('error', '')[-300:]})" if status != "ok" else ""), flush=True)
        return entry

    def run(self, step: str, timeout: float, extra: list[str] | None = None) -> dict:
        self.launch(step, timeout, extra)
        return self.wait(step)

    def skip(self, step: str, reason: str) -> None:
        self.results["steps"][step] = {"status": "skipped", "reason": reason}
        print(f"[{time.time() - self.start:6.1f} s] {step}: skipped ({reason})", flush=True)
        self.save()

    def save(self) -> None:
        self.results["elapsed_s"] = round(time.time() - self.start, 1)
        _write_json(self.out / "gpu_run.json", self.results)
        (self.out / "gpu_run.md").write_text(markdown(self.results))
        self.bundle_logs()  # also now: a run cut short still returns its logs

    def bundle_logs(self) -> None:
        with open(self.out / "gpu_run.log", "wb") as bundle:
            for step in STEPS:
                path = self.work / "logs" / f"{step}.log"
                if not path.is_file():
                    continue
                data = path.read_bytes()
                header = f"\n===== {step} ({len(data)} bytes"
                if len(data) > LOG_TAIL_BYTES:
                    header += f", the last {LOG_TAIL_BYTES} kept"
                    data = data[-LOG_TAIL_BYTES:]
                bundle.write((header + ") =====\n").encode() + data)


def child_env(site: Path | None = None) -> dict:
    """The checkout's backend on this Python's path (nothing is installed); `site` first."""
    paths = ([str(site)] if site else []) + [str(ROOT / "backend")]
    old = os.environ.get("PYTHONPATH")
    return dict(os.environ, PYTHONPATH=os.pathsep.join(paths + ([old] if old else [])), PYTHONUNBUFFERED="1")


def drive(plan: Plan, out: Path, work: Path, only: set[str]) -> int:
    run = Run(plan, out, work)
    wanted = [s for s in STEPS if not only or s in only]
    print(f"gpu_run: {'dry run' if plan.dry_run else 'GPU run'}, steps {', '.join(wanted)}; out {out}, work {work}",
          flush=True)
    if "backend" in wanted:
        run.run("backend", plan.timeouts["backend"])
    for step in BACKGROUND:
        if step in wanted:
            run.launch(step, plan.timeouts[step])
    for step in ("cuda_tests", "timing"):
        if step in wanted:
            run.run(step, plan.timeouts[step])
    if "datagen" in wanted:
        run.wait("datagen")
    data_ready = (work / "data" / "test" / "index.json").is_file()
    if "train" in wanted:
        if not data_ready:
            run.skip("train", "no data: the datagen step did not finish")
        else:
            train_end = min(run.at(plan.budget_s - plan.eval_reserve_s), run.end)
            run.run("train", max(1.0, train_end - time.time()))
    if "evaluate" in wanted:
        if not data_ready:
            run.skip("evaluate", "no data: the datagen step did not finish")
        else:
            run.run("evaluate", plan.timeouts["evaluate"])
    if "gsplat" in wanted:
        run.wait("gsplat")
    run.results["finished_utc"] = _utc(time.time())
    run.save()
    failed = [s for s, e in run.results["steps"].items() if e.get("status") not in ("ok", "skipped")]
    print(f"gpu_run: done in {time.time() - run.start:.0f} s; "
          + (f"not ok: {', '.join(failed)}" if failed else "every step ok") + f"; results in {out}", flush=True)
    return 0


# ------------------------------------------------------------------ the steps (child processes)

class Child:
    def __init__(self, plan: Plan, out: Path, work: Path, deadline: float):
        self.plan, self.out, self.work, self.deadline = plan, out, work, deadline

    def left(self) -> float:
        return self.deadline - time.time()

    def sub(self, command: list[str], timeout: float, env: dict | None = None) -> tuple[int | None, float]:
        """A command whose output goes to this step's log; (exit code or None on timeout, seconds)."""
        started = time.time()
        print(f"$ {' '.join(command)}", flush=True)
        process = subprocess.Popen(command, cwd=ROOT, env=env or child_env(), start_new_session=True)
        try:
            return process.wait(timeout=max(1.0, min(timeout, self.left()))), time.time() - started
        except subprocess.TimeoutExpired:
            _kill_group(process)
            return None, time.time() - started


def step_backend(c: Child) -> dict:
    import torch

    pins = {}
    for line in (ROOT / "tools" / "requirements.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if "==" in line:
            name, version = line.split("==")
            pins[name.strip()] = version.strip()
    here = {name: _version(name) for name in pins}
    differs = {name: {"venv": pins[name], "here": here[name]} for name in pins if here[name] != pins[name]}
    result = {"python": platform.python_version(), "venv_python": "3.11", "executable": sys.executable,
              "packages": here, "differs_from_venv": differs,
              "backend_from": str(ROOT / "backend") + " on PYTHONPATH (nothing installed)",
              "torch_cuda": torch.version.cuda, "cuda_available": torch.cuda.is_available(),
              "cpu_count": os.cpu_count()}
    if torch.cuda.is_available():
        props = torch.cuda.get_device_properties(0)
        result["gpu"] = {"name": props.name, "memory_gib": round(props.total_memory / 2**30, 1),
                         "capability": f"{props.major}.{props.minor}", "multiprocessors": props.multi_processor_count}
    result["nvcc"] = _first_line([shutil.which("nvcc") or "nvcc", "--version"], last=True)
    result["nvidia_smi"] = _first_line(["nvidia-smi", "--query-gpu=name,driver_version,memory.total",
                                        "--format=csv,noheader"])
    result["gsplat_wheels"] = sorted(glob.glob(str(ROOT / GSPLAT_WHEELS)))
    # One reconstruction of two bundled photos with the bundled model, on the device.
    import yonosplat

    samples = ROOT / "backend" / "yonosplat" / "assets" / "samples" / "scene"
    started = time.perf_counter()
    model = yonosplat.load_model(device=c.plan.device, preset=c.plan.smoke_preset)
    photos = [samples / "view_00.jpg", samples / "view_01.jpg"]
    reconstruction = yonosplat.reconstruct(model, photos, dtype=c.plan.dtype)
    result["smoke_reconstruction"] = {"splats": int(reconstruction.scene.means.shape[0]),
                                      "seconds_with_load": round(time.perf_counter() - started, 2),
                                      "device": c.plan.device}
    return result


def step_gsplat(c: Child) -> dict:
    wheels = sorted(glob.glob(str(ROOT / GSPLAT_WHEELS)))
    if not wheels:
        return {"skipped": f"no gsplat wheel at {GSPLAT_WHEELS} (carry it: docs/gpu_run.md); gsplat not tested"}
    site = c.work / "site"
    code, seconds = c.sub([sys.executable, "-m", "pip", "install", "-q", "--no-index", "--no-deps", "--no-compile",
                           "--no-cache-dir", "--upgrade", "--target", str(site), wheels[-1]], 120)
    result = {"wheel": Path(wheels[-1]).name, "install_s": round(seconds, 1)}
    if code != 0:
        return {**result, "error": f"pip install of {Path(wheels[-1]).name} failed (exit {code})"}
    env = child_env(site)
    import torch

    if torch.cuda.is_available():
        major, minor = torch.cuda.get_device_capability(0)
        env.update(TORCH_EXTENSIONS_DIR=str(c.work / "torch_extensions"), MAX_JOBS=str(c.plan.max_jobs),
                   TORCH_CUDA_ARCH_LIST=f"{major}.{minor}")
        timed = c.work / "gsplat_build.json"
        probe = ("import json, sys, time, torch; started = time.perf_counter(); from gsplat.cuda._backend import _C; "
                 "assert _C is not None, 'gsplat built no extension'; "
                 "open(sys.argv[1], 'w').write(json.dumps(time.perf_counter() - started))")
        code, seconds = c.sub([sys.executable, "-c", probe, str(timed)], c.plan.gsplat_build_timeout_s, env)
        built = code == 0 and timed.is_file()
        result["jit_build"] = {"seconds": round(json.loads(timed.read_text()), 1) if built else round(seconds, 1),
                               "ok": built, "max_jobs": c.plan.max_jobs, "arch": env["TORCH_CUDA_ARCH_LIST"],
                               **({} if built else {"error": "timed out" if code is None else f"exit {code}"})}
    else:
        built = False
        result["jit_build"] = {"skipped": "no CUDA on this machine"}
    # Without a built extension, the CUDA tests would only start the build again.
    selection = ["tests/test_cuda.py", "-k", "gsplat"] if built or not torch.cuda.is_available() else []
    result["tests"] = _pytest(c, "gsplat", [*selection, "tests/test_gsplat_reference.py"], env)
    if "error" in result["tests"]:
        result["error"] = result["tests"]["error"]
    if not built and torch.cuda.is_available():
        result["error"] = f"gsplat's CUDA build failed ({result['jit_build']['error']}); its CUDA tests did not run"
    return result


def step_cuda_tests(c: Child) -> dict:
    tests = _pytest(c, "network", ["tests/test_cuda.py", "-k", "network"], child_env())
    return {"tests": tests, **({"error": tests["error"]} if "error" in tests else {})}


def _pytest(c: Child, name: str, arguments: list[str], env: dict) -> dict:
    junit, figures = c.work / f"junit_{name}.xml", c.work / f"figures_{name}.jsonl"
    figures.unlink(missing_ok=True)
    env = dict(env, YONOSPLAT_CUDA_FIGURES=str(figures))
    code, seconds = c.sub([sys.executable, "-m", "pytest", *arguments, "-q", "-rA", "-p", "no:cacheprovider",
                           f"--junitxml={junit}"], c.left() - 5, env)
    cases = _junit(junit) if junit.is_file() else []
    counts = {outcome: sum(case["outcome"] == outcome for case in cases) for outcome in ("passed", "failed", "skipped")}
    result = {"exit_code": code, "seconds": round(seconds, 1), "counts": counts, "cases": cases,
              "figures": [json.loads(line) for line in figures.read_text().splitlines()] if figures.is_file() else []}
    if code != 0 or counts["failed"]:
        result["error"] = (f"{counts['failed']} of {len(cases)} tests failed" if counts["failed"] else
                           "pytest timed out" if code is None else f"pytest exit {code}")
    return result


def _junit(path: Path) -> list[dict]:
    cases = []
    for case in ElementTree.parse(path).getroot().iter("testcase"):
        outcome, message = "passed", None
        for child in case:
            if child.tag in ("failure", "error", "skipped"):
                outcome = "skipped" if child.tag == "skipped" else "failed"
                message = (child.get("message") or child.text or "")[:600]
        cases.append({"name": case.get("name"), "file": case.get("classname"), "seconds": float(case.get("time", 0)),
                      "outcome": outcome, **({"message": message} if message else {})})
    return cases


def step_timing(c: Child) -> dict:
    results = c.work / "timing"
    p = c.plan
    code, seconds = c.sub([sys.executable, "benchmarks/bench_official_speed.py", "--device", p.device, "--size",
                           p.timing_size, "--views", *map(str, p.timing_views), "--precisions", p.timing_precision,
                           "--weights", "seeded", "--preset", p.timing_preset, "--repeats", str(p.timing_repeats),
                           "--results", str(results)], c.left() - 3)
    written = results / "official_speed.json"
    document = json.loads(written.read_text()) if written.is_file() else {}
    return {"exit_code": code, "seconds": round(seconds, 1), **document,
            **({} if code == 0 else {"error": "timed out" if code is None else f"bench_official_speed.py exit {code}"})}


def step_datagen(c: Child) -> dict:
    import torch

    from yonosplat.data.procedural import write_procedural_dataset

    torch.set_num_threads(1)
    p = c.plan
    rows = {}
    for name, scenes, seed, test_fraction in p.data:
        started = time.perf_counter()
        counts = write_procedural_dataset(c.work / name, scenes=scenes, frames=p.frames,
                                          size=(p.data_size, p.data_size), seed=seed, test_fraction=test_fraction,
                                          workers=min(p.datagen_workers, os.cpu_count() or 1))
        rows[name] = {"counts": counts, "seed": seed, "seconds": round(time.perf_counter() - started, 1)}
        print(name, rows[name], flush=True)
    return {"datasets": rows, "frames": p.frames, "size": p.data_size, "workers": p.datagen_workers,
            "engine": "ray-cast (yonosplat.data.procedural, as tools/train_default_model.sh)"}


class StopAfter:
    """`cancel` for yonosplat.train, which asks it once before every step: set `seconds`
    after the first ask (model building does not count) or at an absolute deadline. The
    times of the asks say how many steps ran and how long each took."""

    def __init__(self, seconds: float, deadline: float):
        self.seconds, self.deadline, self.asks = seconds, deadline, []

    def is_set(self) -> bool:
        now = time.time()
        self.asks.append(now)
        return now - self.asks[0] >= self.seconds or now >= self.deadline

    @property
    def steps(self) -> int:  # the last ask stopped the run (or the run ended after a step)
        return max(0, len(self.asks) - 1)

    @property
    def seconds_run(self) -> float:
        return self.asks[-1] - self.asks[0] if self.asks else 0.0

    def rate(self, skip: int = 3) -> float:
        """Steps per second after the first `skip` steps (warm-up: allocation, autotuning)."""
        asks = self.asks[skip:] if len(self.asks) > skip + 2 else self.asks
        return (len(asks) - 1) / (asks[-1] - asks[0]) if len(asks) > 1 and asks[-1] > asks[0] else 0.0


def step_train(c: Child) -> dict:
    import torch

    from yonosplat.errors import Cancelled
    from yonosplat.train.loop import TrainSettings, train

    p = c.plan
    run = c.work / "run"
    shutil.rmtree(run, ignore_errors=True)
    height, width = (int(v) for v in p.train_size.split("x"))
    export_reserve = 25.0 if not p.dry_run else 8.0
    loop_end = min(c.deadline - export_reserve, time.time() + p.train_seconds + 60)
    data = [str(c.work / name) for name, *_ in p.data if (c.work / name / "train" / "index.json").is_file()]
    if not data:
        raise RuntimeError(f"no training data in {c.work} (the datagen step did not finish)")
    base = TrainSettings(
        out=str(run), data=data, steps=100_000, preset=None if p.init else p.preset,
        init=p.init, batch_size=p.batch_size, lr=p.lr, backbone_lr_mult=1.0, warmup=p.warmup, min_views=p.min_views,
        max_views=p.max_views, targets=p.targets, min_gap=p.min_gap, image_size=(height, width),
        depth_weight=p.depth_weight, device=p.device, dtype=p.dtype, workers=p.loader_workers, seed=0, log_every=10,
        save_every=10**6, val_every=0, threads=None if not p.dry_run else 2)
    result = {"preset": p.preset, "init": p.init, "image_size": p.train_size, "batch_size": p.batch_size,
              "views": [p.min_views, p.max_views], "targets": p.targets, "device": p.device, "data": data}
    # 1. a first stretch at the peak learning rate, which measures the step rate (the batch
    #    halves while it does not fit in the GPU's memory)
    while True:
        called = time.time()
        first = StopAfter(p.calibration_s, loop_end)
        try:
            train(base, progress=False, cancel=first)
        except Cancelled:
            pass
        except torch.cuda.OutOfMemoryError:
            if base.batch_size == 1:
                raise
            print(f"out of GPU memory at batch {base.batch_size}: trying {base.batch_size // 2}", flush=True)
            result.setdefault("out_of_memory_at_batch", []).append(base.batch_size)
            base = dataclasses.replace(base, batch_size=base.batch_size // 2)
            result["batch_size"] = base.batch_size
            shutil.rmtree(run, ignore_errors=True)
            torch.cuda.empty_cache()
            continue
        break
    startup = (first.asks[0] if first.asks else time.time()) - called
    rate = first.rate()
    result["calibration"] = {"steps": first.steps, "seconds": round(first.seconds_run, 1),
                             "steps_per_s": round(rate, 3), "startup_s": round(startup, 1)}
    if first.steps == 0:
        raise RuntimeError(f"no training step finished in the first {p.calibration_s} s")
    # 2. the rest, with a schedule (cosine decay, mix-forcing) as long as the time left allows
    loop_s = max(0.0, min(loop_end - time.time() - startup, p.train_seconds - first.seconds_run))
    total = first.steps + max(1, int(rate * loop_s * 0.95))
    second = StopAfter(float("inf"), loop_end)
    settings = dataclasses.replace(base, steps=total, resume=True, t_start=round(total * 0.6),
                                   t_end=round(total * 0.85), save_every=100)
    try:
        done = train(settings, progress=False, cancel=second)
        steps, result["stopped"] = done.final_step, "it finished its schedule"
    except Cancelled:
        steps, result["stopped"] = first.steps + second.steps, "the deadline came first (the last step was saved)"
    except torch.cuda.OutOfMemoryError as exc:  # keep what was saved last (every 100 steps)
        steps = int(json.loads((run / "config.json").read_text())["meta"]["step"])
        result["stopped"] = f"out of GPU memory ({str(exc)[:200]}); the model of step {steps}, saved last, is kept"
    trained = _metric_rows(run)
    seconds = first.seconds_run + second.seconds_run
    result.update(steps=steps, scheduled_steps=total, loop_seconds=round(seconds, 1),
                  steps_per_s=round(steps / max(1e-9, seconds), 3),
                  last_row={k: v for k, v in (trained[-1] if trained else {}).items() if isinstance(v, (int, float))},
                  peak_gpu_gib=round(torch.cuda.max_memory_allocated() / 2**30, 2) if torch.cuda.is_available() else None)
    every = max(1, len(trained) // 40)  # about 40 rows of the curve
    result["loss_curve"] = [{k: r.get(k) for k in ("step", "loss", "psnr", "elapsed")} for r in trained[::every]]
    # 3. the weights in float16, with the bundle's provenance
    sys.path.insert(0, str(ROOT / "tools"))
    import bundle_default_model

    target = bundle_default_model.main(run, (height, width), c.out / "model.safetensors", fp16=True)
    result["model_bytes"] = target.stat().st_size
    result["model_under_16_mib"] = target.stat().st_size < 16 * 2**20
    grids = sorted((run / "val").glob("step_*.png"))  # the validation grid of the last step
    if grids:
        shutil.copy(grids[-1], c.out / "train_val.png")
    if (run / "loss.png").is_file():  # not written without matplotlib
        shutil.copy(run / "loss.png", c.out / "train_loss.png")
    result["fp16_vs_fp32"] = _fp16_agreement(run, target, (height, width))
    return result


def _metric_rows(run: Path) -> list[dict]:
    path = run / "metrics.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []
    return [r for r in rows if "steps_in_row" in r]


def _fp16_agreement(run: Path, target: Path, size: tuple[int, int]) -> dict:
    """The float16 file against the run's float32 weights on one input: relative differences."""
    import torch

    import yonosplat

    full = yonosplat.load_model(run, device="cpu", dtype="fp32")
    half = yonosplat.load_model(target, device="cpu", dtype="fp32")
    images = torch.rand(1, 2, 3, *size, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        a, b = full(images), half(images)
    return {name: float((getattr(b, name) - getattr(a, name)).norm() / getattr(a, name).norm().clamp_min(1e-12))
            for name in ("local_means", "opacities", "sh", "c2w")}


def step_evaluate(c: Child) -> dict:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_quality

    from yonosplat.evaluation.pose import pose_auc

    p = c.plan
    data = c.work / "data"
    folder = c.work / "eval"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir()
    index = bench_quality.make_index(data, p.eval_views, p.eval_targets)
    if p.eval_limit:
        index = dict(list(index.items())[: p.eval_limit])
    (folder / "index.json").write_text(json.dumps(index))
    # (the dry run evaluates its new model alone: the bundled one at 224x224 is slow on a CPU)
    models = {"new": c.out / "model.safetensors", **({"current": Path(p.current_model)} if p.current_model else {})}
    models = {name: path for name, path in models.items() if path.is_file()}
    runs = {}
    for name, checkpoint in models.items():  # all four at once: the GPU has room, the cores too
        for mode, flags in (("posed", ["--given-poses", "--align-steps", str(p.align_steps)]),
                            ("posefree", ["--pose-free", "--align-steps", "0"])):
            log = open(folder / f"{name}_{mode}.log", "w")
            command = [sys.executable, "-m", "yonosplat.cli", "eval", "--checkpoint", str(checkpoint), "--data",
                       str(data), "--index", str(folder / "index.json"), "--out", str(folder / f"{name}_{mode}"),
                       "--device", p.device, "--dtype", p.dtype, "--given-intrinsics", *flags]
            threads = str(max(1, (os.cpu_count() or 4) // 4))  # four of them share the cores
            runs[(name, mode)] = (subprocess.Popen(command, cwd=ROOT, env=dict(child_env(), OMP_NUM_THREADS=threads),
                                                   stdout=log, stderr=subprocess.STDOUT, start_new_session=True), log)
    records = bench_quality.scene_records(data)

    def baselines(subset: dict) -> dict:
        return {"copy nearest context frame": {"psnr": bench_quality.copy_baseline(records, subset)},
                "SIFT + essential matrix": bench_quality.sift_baseline(records, subset)}

    on_all = baselines(index)  # while the evaluations run
    errors = {}
    for (name, mode), (process, log) in runs.items():
        try:
            code = process.wait(timeout=max(1.0, c.left() - 8))
        except subprocess.TimeoutExpired:
            _kill_group(process)
            code = None
        log.close()
        text = (folder / f"{name}_{mode}.log").read_text(errors="replace")
        print(f"----- eval {name} {mode} (exit {code})\n{text[-3000:]}", flush=True)
        if code != 0:
            errors[f"{name}_{mode}"] = "timed out (partial results kept)" if code is None else text[-600:]
    documents = {key: json.loads((folder / f"{key[0]}_{key[1]}" / "metrics.json").read_text())
                 for key in runs if (folder / f"{key[0]}_{key[1]}" / "metrics.json").is_file()}
    # Every row over the same scenes: those that every finished evaluation reached.
    common = set(index)
    for document in documents.values():
        common &= set(document.get("scenes", {}))
    common = sorted(common)
    subset = {key: index[key] for key in common}
    rows = (on_all if len(common) == len(index) else baselines(subset)) if common else {}
    for name in models:
        row = {}
        posed, free = documents.get((name, "posed")), documents.get((name, "posefree"))
        if posed and common:
            for metric in ("psnr", "ssim"):
                row[metric] = _scene_mean([posed["scenes"][k]["targets"] for k in common], metric)
        if free and common:
            row.update(pose_auc([e for k in common for e in free["scenes"][k]["pose_errors"]["error"]]))
        label = (posed or free or {}).get("model", name)
        rows[f"{name} model ({label})"] = row
    result = {"scenes": len(common), "scenes_in_index": len(index), "context_views": p.eval_views,
              "targets": p.eval_targets, "align_steps": p.align_steps, "device": p.device, "rows": rows,
              "dtype": p.dtype + (" (bf16 where the device multiplies bf16 natively, as benchmarks/bench_quality.py)"
                                  if p.dtype == "auto" else "")}
    new = next((r for k, r in rows.items() if k.startswith("new ")), {})
    current = next((r for k, r in rows.items() if k.startswith("current ")), {})
    if new.get("psnr") is not None and current.get("psnr") is not None:
        result["new_minus_current"] = {k: new[k] - current[k] for k in ("psnr", "ssim", "auc@5", "auc@10", "auc@20")
                                       if new.get(k) is not None and current.get(k) is not None}
        result["new_beats_current"] = bool(new["psnr"] > current["psnr"]
                                           and (new.get("auc@20") or 0) >= (current.get("auc@20") or 0))
    if errors:
        result["error"] = "; ".join(f"{k}: {v}" for k, v in errors.items())[:1500]
    return result


def _scene_mean(scenes: list[dict], metric: str) -> float | None:
    """Each scene averaged over its targets, then the scenes (as `yonosplat eval` does)."""
    values = [[t[metric] for t in targets.values() if t.get(metric) is not None] for targets in scenes]
    means = [sum(v) / len(v) for v in values if v]
    return sum(means) / len(means) if means else None


CHILDREN = {"backend": step_backend, "gsplat": step_gsplat, "cuda_tests": step_cuda_tests, "timing": step_timing,
            "datagen": step_datagen, "train": step_train, "evaluate": step_evaluate}


def run_child(step: str, plan: Plan, out: Path, work: Path, deadline: float) -> int:
    child = Child(plan, out, work, deadline)
    started = time.time()
    try:
        if step in os.environ.get("GPU_RUN_FAIL_STEPS", "").split(","):  # tests/test_gpu_run.py: one step failing
            raise RuntimeError(f"failure injected into {step} by GPU_RUN_FAIL_STEPS")
        result = CHILDREN[step](child)
        code = 1 if result.get("error") else 0
    except BaseException as exc:  # recorded, and the driver goes on with the other steps
        import traceback

        traceback.print_exc()
        result, code = {"error": f"{type(exc).__name__}: {exc}"[:1500]}, 1
    result["step_seconds"] = round(time.time() - started, 1)
    _write_json(work / "results" / f"{step}.json", result)
    return code


# ------------------------------------------------------------------ the report

def markdown(results: dict) -> str:
    steps = results.get("steps", {})
    kind = "dry run on a CPU (toy sizes; the figures mean nothing)" if results.get("dry_run") else "GPU run"
    lines = [f"# tools/gpu_run.sh: {kind}", "",
             f"Started {results.get('started_utc')} on {results.get('host')}, {results.get('elapsed_s')} s so far"
             + (f", finished {results['finished_utc']}" if results.get("finished_utc") else "") + ".", "",
             "| step | status | seconds | note |", "|---|---|---|---|"]
    for step in STEPS:
        entry = steps.get(step)
        if entry:
            note = entry.get("reason") or entry.get("skipped") or (entry.get("error") or "")[-160:]
            note = " ".join(str(note).split()).replace("|", "/")
            lines.append(f"| {step} | {entry.get('status')} | {entry.get('seconds', '-')} | {note} |")
    backend = steps.get("backend", {})
    if backend.get("python"):
        gpu = backend.get("gpu") or {}
        lines += ["", "## Environment", "",
                  f"Python {backend['python']} (.venv: {backend['venv_python']}), "
                  f"torch CUDA {backend.get('torch_cuda')}, "
                  f"GPU {gpu.get('name', 'none')} ({gpu.get('memory_gib', '-')} GiB, capability "
                  f"{gpu.get('capability', '-')}), {backend.get('cpu_count')} cores; nvcc: {backend.get('nvcc')}.",
                  f"Backend: {backend.get('backend_from')}. "
                  f"Smoke reconstruction: {backend.get('smoke_reconstruction')}.",
                  "", "Packages that differ from .venv's pins (tools/requirements.txt):", "",
                  "| package | .venv | here |", "|---|---|---|"]
        lines += [f"| {name} | {v['venv']} | {v['here'] or 'absent'} |"
                  for name, v in backend.get("differs_from_venv", {}).items()]
    for step in ("gsplat", "cuda_tests"):
        entry = steps.get(step, {})
        tests = entry.get("tests")
        if step == "gsplat" and entry.get("jit_build"):
            lines += ["", f"gsplat ({entry.get('wheel')}): JIT build {entry['jit_build']}."]
        if tests:
            lines += ["", f"## Tests: {step} ({tests['counts']})", "", "| test | outcome | seconds | message |",
                      "|---|---|---|---|"]
            for case in tests["cases"]:
                message = " ".join((case.get("message") or "").split())[:200].replace("|", "/")
                lines.append(f"| {case['name']} | {case['outcome']} | {case['seconds']:.1f} | {message} |")
            for figure in tests.get("figures", []):
                lines.append(f"\n`{json.dumps(figure)[:1500]}`")
    timing = steps.get("timing", {})
    if timing.get("rows"):
        lines += ["", f"## The paper's timing: {timing.get('preset')} network, {timing.get('size')}, "
                      f"{timing.get('device')}, {timing.get('weights')} weights", "",
                  "| precision | views | best (s) | all runs (s) | peak GPU memory (GiB) |", "|---|---|---|---|---|"]
        for row in timing["rows"]:
            peak = row.get("peak_gpu_gib")
            runs = ", ".join(f"{t:.3f}" for t in row["seconds"])
            lines.append(f"| {row['precision']} | {row['views']} | {row['best']:.3f} | {runs} | "
                         f"{'-' if peak is None else f'{peak:.2f}'} |")
        lines += ["", f"Paper: {PAPER_100_VIEWS}."]
    train = steps.get("train", {})
    if train.get("steps") is not None:
        lines += ["", "## Training", "",
                  f"{train['preset']} from {train.get('init') or 'scratch'}, {train['image_size']}, batch "
                  f"{train['batch_size']}, {train['views'][0]}-{train['views'][1]} views, {train['targets']} targets, "
                  f"on {train['device']}: {train['steps']} steps (schedule {train.get('scheduled_steps')}) in "
                  f"{train['loop_seconds']} s ({train['steps_per_s']} steps/s; "
                  f"calibration {train.get('calibration')}); "
                  f"{train.get('stopped')}. Peak GPU memory {train.get('peak_gpu_gib')} GiB. Last row: "
                  f"{ {k: round(v, 4) for k, v in train.get('last_row', {}).items()} }.",
                  f"Weights: model.safetensors, {train.get('model_bytes')} bytes (fp16, under 16 MiB: "
                  f"{train.get('model_under_16_mib')}); fp16 against fp32 (relative): {train.get('fp16_vs_fp32')}."]
    evaluation = steps.get("evaluate", {})
    if evaluation.get("rows"):
        lines += ["", f"## Quality on {evaluation['scenes']} held-out scenes (of {evaluation['scenes_in_index']}), "
                      f"{evaluation['context_views']} context views, {evaluation['targets']} targets, "
                      f"target alignment {evaluation['align_steps']} steps, on {evaluation['device']}", "",
                  "| method | PSNR (given poses) | SSIM | AUC@5 | AUC@10 | AUC@20 (pose-free) |",
                  "|---|---|---|---|---|---|"]
        for name, row in evaluation["rows"].items():
            cells = [_fmt(row.get("psnr"), 2)] + [_fmt(row.get(k)) for k in ("ssim", "auc@5", "auc@10", "auc@20")]
            lines.append(f"| {name} | {' | '.join(cells)} |")
        if "new_beats_current" in evaluation:
            lines += ["", f"New minus current: {evaluation['new_minus_current']}; beats the bundled model "
                          f"(PSNR higher, AUC@20 not lower): {evaluation['new_beats_current']}."]
    return "\n".join(lines) + "\n"


def _fmt(value, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


# ------------------------------------------------------------------ small helpers

def _utc(seconds: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(seconds))


def _write_json(path: Path, document: dict) -> None:
    temporary = path.with_suffix(".tmp")
    temporary.write_text(json.dumps(document, indent=1, default=str))
    temporary.replace(path)


def _tail(path: Path, characters: int) -> str:
    return path.read_text(errors="replace")[-characters:] if path.is_file() else ""


def _kill_group(process: subprocess.Popen) -> None:
    """Stop a child we started and everything it started (its own process group)."""
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    process.wait()


def _version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def _first_line(command: list[str], last: bool = False) -> str | None:
    try:
        text = subprocess.run(command, capture_output=True, text=True, timeout=20).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        return None
    lines = [line for line in text.splitlines() if line.strip()]
    return (lines[-1] if last else lines[0]) if lines else None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dry-run", action="store_true", help="every step on the CPU at toy sizes")
    parser.add_argument("--out", type=Path, default=os.environ.get("OUT"), help="results folder (default: $OUT)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/yonosplat_gpu_run"),
                        help="scratch folder: data, the training run, logs (default /tmp/yonosplat_gpu_run)")
    parser.add_argument("--only", default="", help=f"comma-separated steps of {', '.join(STEPS)}")
    parser.add_argument("--budget", type=float, default=None, help="seconds for the whole run (default 540; dry 240)")
    parser.add_argument("--train-seconds", type=float, default=None, help="the training loop's wall time, at most")
    parser.add_argument("--child", choices=STEPS, help=argparse.SUPPRESS)
    parser.add_argument("--deadline", type=float, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.out is None:
        parser.error("no results folder: set OUT or pass --out")
    plan = Plan.toy() if args.dry_run else Plan()
    if args.budget:
        plan = dataclasses.replace(plan, budget_s=args.budget)
    if args.train_seconds:
        plan = dataclasses.replace(plan, train_seconds=args.train_seconds)
    out = args.out.resolve()
    work = args.work.resolve()
    if args.child:
        plan = Plan(**json.loads((work / "plan.json").read_text()))
        return run_child(args.child, plan, out, work, args.deadline or time.time() + 600)
    only = {s.strip() for s in args.only.split(",") if s.strip()}
    unknown = only - set(STEPS)
    if unknown:
        parser.error(f"--only {','.join(sorted(unknown))}: choose from {', '.join(STEPS)}")
    return drive(plan, out, work, only)


if __name__ == "__main__":
    sys.exit(main())
