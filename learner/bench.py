"""`python -m learner.bench [--preset tiny|XS|S|minigrid3|minihack4|minihack8|minigrid3-cpu]
[--algo dreamerv2|dreamerv3] [--obs pixels|symbolic] [--length T]
[--runs naive,full,p2e,compiled]
[--batch B] [--device cpu|cuda] [--threads N] [--updates N] [--sheeprl-python PATH] [--out PATH]
[--profile]`.

Seconds per `Agent.update` step (world model + actor-critic), with and without Plan2Explore,
on random batches of 16 x 64 made once up front, 2 threads, CPU, fixed seeds; median and IQR
of the timed updates after warm-up. The machine is shared and noisy, so the headline figure is
a ratio against a naive reference in the same run: a plain `nn.GRUCell` RSSM of the same sizes
with the model's encoder and decoder, doing only the world-model update (KL + reconstruction,
one Adam step). Each configuration lives in a fresh worker process; the workers take turns, one
update each per round, so load bursts hit them alike, and ratios are medians of per-round ones.
Peak memory is each worker's own RSS high-water mark (getrusage); tracemalloc would miss it,
as tensors come from torch's C++ allocator. `rss_base_mb`: the mark before the model is built.
XS/dreamerv3/pixels on the CPU is also timed against sheeprl's DreamerV3 XS gradient step, run
by this bench in the same round-robin: a "sheeprl" worker, `scripts/bench_sheeprl.py` (sheeprl's
own agent, configs and `train`; its docstring says what one step includes), started with the
interpreter of a venv that has sheeprl (`--sheeprl-python`; by default `.venv-sheeprl/bin/python`
when it exists: deploy/sheeprl-constraints.txt says how to make it). `full_over_sheeprl` is the
median of the per-round ratios; without that interpreter the bench says so and gives no ratio.
The paper presets (minigrid3, minihack4, minihack8) are timed as the paper ran them:
DreamerV2 sizes, 16 x 50, their own action count; `--runs full` skips the slow reference.
`minigrid3-cpu` is timed at that run preset's own settings and batch (4 x 16, symbolic).
`compiled` (not in the default runs: minutes of compiling in its warm-up) is `full` with
`compile=inductor`; from the same seed and batches its losses follow `full`'s to float rounding,
and `compiled_loss_gap` is the largest relative difference of their world-model losses.
`--device cuda` times on the GPU (synchronised after each update; deploy/gpu_measure.sh).
`--profile` instead prints the top ops of one update (torch.profiler, self CPU time) and the
learner functions by cumulative time (cProfile).
"""

import argparse
import cProfile
import datetime
import json
import os
import platform
import pstats
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from learner.agent import Agent
from learner.config import load
from learner.nets import ACTIVATIONS, make_encoder_decoder

ROOT = Path(__file__).resolve().parents[1]
BATCH, SEED = 16, 0  # BATCH: the default --batch
RUN_PRESETS = {"minigrid3-cpu": "symbolic"}  # timed at their own batch shape, in this obs mode
OBS = {"pixels": ((64, 64, 3), 256), "symbolic": ((7, 7, 3), 11)}  # shape, values < high
PAPER_ACTIONS = {"minigrid3": 7, "minihack4": 8, "minihack8": 8}  # other presets: 7
RUNS = ("naive", "full", "p2e", "compiled")
SHEEPRL_PYTHON = ROOT / ".venv-sheeprl/bin/python"  # the default --sheeprl-python, if it exists
SHEEPRL_WORKER = ROOT / "scripts/bench_sheeprl.py"


def make_batch(obs: str, gen: torch.Generator, length: int, actions: int, batch: int = BATCH
               ) -> dict[str, torch.Tensor]:
    shape, high = OBS[obs]
    is_first = (torch.arange(length) == 0).expand(batch, -1).clone()
    action = F.one_hot(torch.randint(0, actions, (batch, length), generator=gen), actions)
    return {"obs": torch.randint(0, high, (batch, length, *shape), generator=gen,
                                 dtype=torch.uint8),
            "action": action.float(), "reward": torch.randn(batch, length, generator=gen),
            "is_first": is_first, "is_terminal": torch.zeros(batch, length, dtype=torch.bool),
            "valid": torch.ones(batch, length, dtype=torch.bool)}


class NaiveWorldModel(nn.Module):
    """What a straightforward implementation costs: GRUCell RSSM, a Python loop over time,
    posterior and prior per step, straight-through samples, KL + reconstruction, Adam."""

    def __init__(self, obs: str, config, actions: int):
        super().__init__()
        m, act = config.model, ACTIVATIONS[config.model.act]
        self.stoch, self.classes = m.stoch, m.classes
        latent = m.stoch * m.classes
        self.encoder, self.decoder = make_encoder_decoder(OBS[obs][0], "uint8", m.deter + latent, m)
        self.img_in = nn.Sequential(nn.Linear(latent + actions, m.units), act())
        self.gru = nn.GRUCell(m.units, m.deter)
        self.prior = nn.Sequential(nn.Linear(m.deter, m.units), act(), nn.Linear(m.units, latent))
        self.post = nn.Sequential(nn.Linear(m.deter + self.encoder.out_dim, m.units), act(),
                                  nn.Linear(m.units, latent))
        self.optimizer = torch.optim.Adam(self.parameters(), config.world_model.lr,
                                          eps=config.world_model.eps)

    def sample(self, logits: torch.Tensor) -> torch.Tensor:
        probs = logits.unflatten(-1, (self.stoch, self.classes)).softmax(-1)
        index = torch.multinomial(probs.detach().flatten(0, 1), 1).squeeze(-1)
        onehot = F.one_hot(index, self.classes).float().view_as(probs)
        return (onehot + (probs - probs.detach())).flatten(1)

    def train_step(self, batch: dict[str, torch.Tensor]) -> float:
        embed = self.encoder(batch["obs"])
        batch_size, length = embed.shape[:2]
        h = embed.new_zeros(batch_size, self.gru.hidden_size)
        z = embed.new_zeros(batch_size, self.stoch * self.classes)
        feats, posts, priors = [], [], []
        for t in range(length):
            keep = (~batch["is_first"][:, t]).float().unsqueeze(-1)
            h, z = h * keep, z * keep
            h = self.gru(self.img_in(torch.cat([z, batch["action"][:, t] * keep], -1)), h)
            priors.append(self.prior(h))
            posts.append(self.post(torch.cat([h, embed[:, t]], -1)))
            z = self.sample(posts[-1])
            feats.append(torch.cat([h, z], -1))
        post, prior = (torch.stack(x, 1).unflatten(-1, (self.stoch, self.classes)).log_softmax(-1)
                       for x in (posts, priors))
        kl = (post.exp() * (post - prior)).sum((-2, -1)).mean()
        loss = self.decoder.loss(torch.stack(feats, 1), batch["obs"]).mean() + kl
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return float(loss.detach())


def max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def batches(args) -> list[dict[str, torch.Tensor]]:
    """Two fixed random batches (updates alternate between them); also sets threads and seed."""
    torch.set_num_threads(args.threads)
    torch.manual_seed(SEED)
    gen = torch.Generator().manual_seed(SEED)
    return [{k: v.to(args.device) for k, v in make_batch(
        args.obs, gen, args.length, args.actions, args.batch).items()} for _ in range(2)]


def build(args, run: str):
    """(update function, parameter counts per part)."""
    config = load([args.algo, args.preset] + (["p2e"] if run == "p2e" else []),
                  [f"batch_size={args.batch}", f"batch_length={args.length}"]
                  + (["compile=inductor"] if run == "compiled" else []))
    if run == "naive":
        model = NaiveWorldModel(args.obs, config, args.actions).to(args.device)
        return model.train_step, {"world_model": sum(p.numel() for p in model.parameters())}
    agent = Agent(OBS[args.obs][0], "uint8", args.actions, config).to(args.device)
    return agent.update, agent.num_parameters()


def worker(args) -> None:
    """One configuration in this fresh process: prints its sizes, then times one update per
    line read from stdin (the index of the update), so the parent can interleave configs."""
    data = batches(args)
    base = max_rss_mb()
    step, params = build(args, args.worker)
    print(json.dumps({"params": {**params, "total": sum(params.values())},
                      "rss_base_mb": base}), flush=True)
    cuda = args.device.startswith("cuda")
    for line in sys.stdin:
        start = time.perf_counter()
        loss = step(data[int(line) % 2])
        if cuda:
            torch.cuda.synchronize()
        loss = loss if isinstance(loss, float) else loss["world_model_loss"]
        print(json.dumps({"s": time.perf_counter() - start, "loss": loss,
                          "rss_peak_mb": max_rss_mb(),
                          **({"gpu_peak_mb": torch.cuda.max_memory_allocated() / 2**20}
                             if cuda else {})}), flush=True)


def profile(args) -> None:
    """One full update after a warm-up: top ops by self CPU time, learner functions by time."""
    data = batches(args)
    step, _ = build(args, "full")
    step(data[0])
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU],
                                record_shapes=True) as prof:
        step(data[1])
    for by_shape in (False, True):
        print(prof.key_averages(group_by_input_shape=by_shape).table(
            sort_by="self_cpu_time_total", row_limit=15, max_name_column_width=40,
            max_shapes_column_width=60))
    calls = cProfile.Profile()
    calls.runcall(step, data[0])
    pstats.Stats(calls).sort_stats("cumulative").print_stats(r"learner/(?!bench)", 15)


def sheeprl_comparable(args) -> bool:
    """Whether this configuration is the one sheeprl's XS DreamerV3 worker times."""
    return ((args.preset, args.algo, args.obs, args.device) == ("XS", "dreamerv3", "pixels", "cpu")
            and "full" in args.runs)


def sheeprl_version(python: str) -> str | None:
    """sheeprl's version in the venv of that interpreter; None if it has none."""
    done = subprocess.run([python, "-c", "from importlib.metadata import version; "
                           "print(version('sheeprl'))"], capture_output=True, text=True,
                          timeout=120)
    return done.stdout.strip() if done.returncode == 0 else None


def worker_command(args, run: str) -> list[str]:
    if run == "sheeprl":  # -P: scripts/ (the script's folder) is not put on its sys.path
        return [args.sheeprl_python, "-P", str(SHEEPRL_WORKER), "--threads", str(args.threads),
                "--actions", str(args.actions), "--batch", str(args.batch),
                "--length", str(args.length)]
    return [sys.executable, "-m", "learner.bench", "--preset", args.preset, "--algo", args.algo,
            "--obs", args.obs, "--length", str(args.length), "--batch", str(args.batch),
            "--device", args.device,
            "--threads", str(args.threads), "--worker", run]


def read_line(run: str, proc: subprocess.Popen) -> dict:
    line = proc.stdout.readline()
    if not line:
        raise SystemExit(f"bench: the {run} worker exited (status {proc.wait()}) before answering;"
                         " its error is above")
    return json.loads(line)


def bench(args) -> dict:
    """Round-robin over one worker process per configuration, one update at a time, so that
    the machine's bursts of load hit every configuration alike; ratios are per round."""
    runs_here = args.runs + (["sheeprl"] if args.sheeprl else [])
    procs = {run: subprocess.Popen(worker_command(args, run), cwd=ROOT, text=True,
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE)
             for run in runs_here}
    runs = {run: {**read_line(run, p), "times_s": [], "losses": []} for run, p in procs.items()}
    for i in range(args.warmup + args.updates):
        for run, p in procs.items():
            print(i, file=p.stdin, flush=True)
            out = read_line(run, p)
            runs[run].update({k: v for k, v in out.items() if k not in ("s", "loss")})
            runs[run]["losses"].append(out.get("loss"))
            if i >= args.warmup:
                runs[run]["times_s"].append(out["s"])
        print(f"  round {i + 1}/{args.warmup + args.updates}", file=sys.stderr, flush=True)
    for p in procs.values():
        p.stdin.close()
        p.wait()
    for r in runs.values():
        q1, r["median_s"], q3 = statistics.quantiles(r["times_s"], n=4, method="inclusive")
        r["iqr_s"] = q3 - q1
    ratios = {f"{run}_over_{ref}": statistics.median(
        a / b for a, b in zip(runs[run]["times_s"], runs[ref]["times_s"]))
        for run, ref in (("full", "naive"), ("p2e", "naive"), ("full", "sheeprl"),
                         ("compiled", "naive"), ("compiled", "full"), ("compiled", "sheeprl"))
        if run in runs and ref in runs}
    if {"full", "compiled"} <= runs.keys():
        ratios["compiled_loss_gap"] = max(abs(a - b) / abs(b) for a, b in zip(
            runs["compiled"]["losses"], runs["full"]["losses"]))
    result = {"date": datetime.datetime.now().isoformat(timespec="seconds"),
              "torch": torch.__version__, "python": platform.python_version(),
              "cpus": os.cpu_count(), "load_avg_1_5_15": os.getloadavg(),
              "preset": args.preset, "algo": args.algo, "obs": args.obs, "device": args.device,
              **({"gpu": torch.cuda.get_device_name()} if args.device.startswith("cuda") else {}),
              "batch": [args.batch, args.length], "actions": args.actions, "threads": args.threads,
              "warmup": args.warmup, "updates": args.updates, "runs": runs, **ratios,
              "target_full_over_naive": 1.0}
    if args.sheeprl:
        result.update({"sheeprl": args.sheeprl, "target_full_over_sheeprl": 0.5})
    elif args.sheeprl_missing:
        result["sheeprl"] = {"measured": False, "why": args.sheeprl_missing}
    return result


def report(result: dict) -> None:
    print(f"learner bench: {result['preset']} {result['algo']} {result['obs']}, batch "
          f"{result['batch'][0]} x {result['batch'][1]}, {result['threads']} threads, {result['device']}, "
          f"{result['warmup']} warm-up + "
          f"{result['updates']} timed updates, torch {result['torch']}")
    print(f"{'run':<7} {'median s':>9} {'IQR s':>7} {'peak RSS MB':>12} {'base MB':>8} "
          f"{'params':>11}")
    runs = result["runs"]
    for run, r in runs.items():
        print(f"{run:<7} {r['median_s']:>9.3f} {r['iqr_s']:>7.3f} {r['rss_peak_mb']:>12.0f} "
              f"{r['rss_base_mb']:>8.0f} {r['params']['total']:>11,}")
    for run in ("full", "p2e", "sheeprl"):
        if run in runs:
            parts = runs[run]["params"].items()
            print(f"params {run}: " + ", ".join(f"{k} {v:,}" for k, v in parts))
    for run in ("full", "p2e", "compiled"):
        if f"{run}_over_naive" in result:
            print(f"{run} / naive_wm_only  {result[f'{run}_over_naive']:.2f}"
                  + ("  (target <= 1.0)" if run == "full" else ""))
    if "compiled_over_full" in result:
        print(f"compiled / full  {result['compiled_over_full']:.2f}; world-model losses apart "
              f"by at most {result['compiled_loss_gap']:.1e} (relative)")
    sheeprl = result.get("sheeprl")
    for run in ("full", "compiled"):
        if f"{run}_over_sheeprl" in result:
            print(f"{run} / sheeprl {sheeprl['version']} (measured in this run, alternated)  "
                  f"{result[f'{run}_over_sheeprl']:.2f}  (target <= 0.5)")
    if sheeprl and "full_over_sheeprl" not in result:
        print(f"full / sheeprl: not measured, no ratio ({sheeprl['why']})")


def find_sheeprl(parser, args, given: bool) -> None:
    """Sets args.sheeprl (what the sheeprl run is, or None) and args.sheeprl_missing (why there
    is none, or None), checking the interpreter before any worker starts."""
    args.sheeprl, args.sheeprl_missing = None, None
    if not sheeprl_comparable(args):
        if given:
            print("bench: --sheeprl-python is used only for XS dreamerv3 pixels on the CPU with "
                  "the full run", file=sys.stderr)
        return
    if not given:
        if not (SHEEPRL_PYTHON.is_file() and os.access(SHEEPRL_PYTHON, os.X_OK)):
            default = os.path.relpath(SHEEPRL_PYTHON, ROOT)
            args.sheeprl_missing = (f"no --sheeprl-python and no {default}; "
                                    "deploy/sheeprl-constraints.txt says how to make it")
            return
        args.sheeprl_python = str(SHEEPRL_PYTHON)
    version = sheeprl_version(args.sheeprl_python)
    if version is None:
        parser.error(f"--sheeprl-python {args.sheeprl_python}: that interpreter has no sheeprl")
    args.sheeprl = {"version": version, "python": args.sheeprl_python, "measured": True,
                    "how": "in this run, in turn with the other runs (scripts/bench_sheeprl.py)"}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m learner.bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="XS",
                        choices=("tiny", "XS", "S", *PAPER_ACTIONS, *RUN_PRESETS))
    parser.add_argument("--algo", choices=("dreamerv2", "dreamerv3"),
                        help="dreamerv3; a paper preset: dreamerv2")
    parser.add_argument("--obs", choices=tuple(OBS), help="pixels (a run preset: its own)")
    parser.add_argument("--length", type=int, help="batch length (64; a paper preset: 50)")
    parser.add_argument("--batch", type=int, help=f"batch size ({BATCH}; a run preset: its own)")
    parser.add_argument("--runs", default="naive,full,p2e",
                        help=f"which configurations to time, of {','.join(RUNS)}")
    parser.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--updates", type=int, help="timed updates (5; tiny: 20)")
    parser.add_argument("--warmup", type=int, help="untimed updates first (2; tiny: 3)")
    parser.add_argument("--sheeprl-python", metavar="PATH",
                        help="interpreter of a venv with sheeprl, for the XS/dreamerv3/pixels "
                             "comparison (default: .venv-sheeprl/bin/python if it exists)")
    parser.add_argument("--out", type=Path, help="docs/bench/learner_<preset>_<algo>_<obs>.json")
    parser.add_argument("--profile", action="store_true", help="profile one update instead")
    parser.add_argument("--worker", choices=RUNS, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    small, paper = args.preset in ("tiny", *RUN_PRESETS), args.preset in PAPER_ACTIONS
    own = load([args.preset]) if args.preset in RUN_PRESETS else None
    if own is not None:  # a run preset fixes its loss settings and observations
        for flag, given, its in (("--algo", args.algo, own.algo),
                                 ("--obs", args.obs, RUN_PRESETS[args.preset])):
            if given not in (None, its):
                parser.error(f"{flag} {given}: {args.preset} is {its}")
        args.algo, args.obs = own.algo, RUN_PRESETS[args.preset]
    args.algo = args.algo or ("dreamerv2" if paper else "dreamerv3")
    args.obs = args.obs or "pixels"
    if args.length is None:
        args.length = 50 if paper else own.batch_length if own else 64
    if args.batch is None:
        args.batch = own.batch_size if own else BATCH
    if args.length < 1 or args.batch < 1:
        parser.error("--length and --batch must be at least 1")
    args.actions = PAPER_ACTIONS.get(args.preset, 7)
    args.runs = args.runs.split(",")
    if not set(args.runs) <= set(RUNS):
        parser.error(f"--runs: choose from {','.join(RUNS)}")
    args.updates = (20 if small else 5) if args.updates is None else args.updates
    args.warmup = (3 if small else 2) if args.warmup is None else args.warmup
    if args.updates < 2 or args.warmup < 0:
        parser.error("--updates must be at least 2 (for the IQR), --warmup at least 0")
    given = args.sheeprl_python is not None
    if given:
        if not (Path(args.sheeprl_python).is_file() and os.access(args.sheeprl_python, os.X_OK)):
            parser.error(f"--sheeprl-python {args.sheeprl_python}: no such executable file")
        # the workers start in ROOT; not resolved, as a venv's interpreter is a link out of it
        args.sheeprl_python = os.path.abspath(args.sheeprl_python)
    if args.worker:
        worker(args)
    elif args.profile:
        profile(args)
    else:
        find_sheeprl(parser, args, given)
        result = bench(args)
        report(result)
        out = args.out or ROOT / f"docs/bench/learner_{args.preset}_{args.algo}_{args.obs}.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
