"""Per-chunk inference latency of MoSS against the bare expert, loop vs fused, eager vs compiled.

    python benchmarks/latency.py [--quick] [--threads 1] [--repeats 15] [--warmup 3]
                                 [--experts gr00t_n15,pi0] [--batches 1,32] [--streams 0,1,2,3,4]
                                 [--no-compile] [--no-full] [--out benchmarks/results/latency.json]

Cases: for each expert at small size, batch 1 and 32, the bare expert and +1..+4 streams
(tactile, torque, wrench, force on a robosuite_panda with a fourth sensor), each on the
per-stream path ("loop") and the fused path, eager and torch.compile'd; then full size at
batch 1 with 0 and 2 streams (eager, loop and fused).

Method: every case is built once and warmed up (``--warmup`` chunks; compiled cases compile
there); then ``--repeats`` rounds run one chunk of *every* case per round, in a shuffled
order, so a slow spell of the machine hits all cases alike.  Reported: the median ms per
chunk and the spread (interquartile range), the latency ratio to the bare expert of the same
expert/size/batch/mode, and beside it the FLOP ratio counted by ``moss_core.build_table.count_flops``
(batch 1; FLOPs scale linearly in the batch).  A load average above 0.5 prints a warning:
numbers from a busy machine are not worth publishing.

On CUDA (when present) the same cases run under bf16 autocast, timed with synchronisation.
--quick: both experts, batch 1, 0, 2 and 4 streams, eager, 5 repeats, no full size (a check
that the script works, not a measurement).

--kv-flops [--streams 0,1,2] [--no-full] [--kv-tokens 256]: times nothing; counts the FLOPs of
one ``sample()`` (batch 1, observe + every denoising step) of gr00t_n15 with the memory K/V
cache (the cross blocks' K/V of h_t projected once per call, gr00t_n15.blocks.MemoryKV) and
without it (``cache_static=False``), at small and full size, for h_t from the ``lowdim``
backbone (what the latency cases run: a few tokens) and a VLM-sized h_t of ``--kv-tokens``
tokens (the ``cached`` backbone).  The models are built on the meta device (no memory, no
arithmetic), so the full size costs seconds, not its 20 GB.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import random
import statistics
import time
from contextlib import nullcontext
from pathlib import Path
from types import SimpleNamespace

import torch
from rich.console import Console
from rich.table import Table
from torch.utils.flop_counter import FlopCounterMode

from moss_core.builder import build_policy, example_batch, resolve_embodiment
from moss_core.io import atomic_write_json
from moss_core.build_table import count_flops
from moss_core.specs import SensorSpec

STREAMS = ("tactile", "torque", "wrench", "force")


def embodiment_with_four_sensors():
    """robosuite_panda plus a 6-d force sensor, so +4 streams can be built."""
    emb = resolve_embodiment("robosuite_panda")
    sensors = dict(emb.sensors)
    sensors.setdefault("force", SensorSpec(modality="force", dim=6))
    return dataclasses.replace(emb, sensors=sensors)


@dataclasses.dataclass
class Case:
    expert: str
    size: str
    batch: int
    streams: int
    fused: bool
    compiled: bool
    run: object = None  # () -> None, one chunk
    flops: int = 0
    times: list = dataclasses.field(default_factory=list)

    @property
    def mode(self) -> str:
        return ("fused" if self.fused else "loop") + (" compiled" if self.compiled else "")

    @property
    def key(self) -> tuple:
        return (self.expert, self.size, self.batch, self.mode)


def make_run(model, batch, device, compiled: bool):
    """A closure running one chunk: observe + every denoising step, synchronised on CUDA."""
    sample = model.sample
    if compiled:
        velocity = torch.compile(model.velocity, dynamic=False)
        model.velocity = velocity  # sample() calls self.velocity: compile the per-step function
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else nullcontext()
    gen = torch.Generator(device=device)

    def run():
        gen.manual_seed(0)
        with autocast:
            sample(batch, generator=gen)
        if device.type == "cuda":
            torch.cuda.synchronize()

    return run


def build_case(case: Case, emb, device, flop_cache: dict) -> None:
    mods = list(STREAMS[: case.streams])
    torch.manual_seed(0)
    model = build_policy(emb, mods, expert=case.expert, size=case.size, backbone_kwargs={"env_dim": 12},
                         fused_streams=case.fused).to(device).eval()
    key = (case.expert, case.size, case.streams)
    if key not in flop_cache:
        flop_cache[key] = count_flops(model).total
    case.flops = flop_cache[key] * case.batch
    batch = example_batch(model, case.batch, generator=torch.Generator(device=device).manual_seed(0))
    case.run = make_run(model, batch, device, case.compiled)


def cases_for(args) -> list[Case]:
    out = []
    for expert in args.experts:
        for batch in args.batches:
            for n in args.streams:
                for compiled in ([False] if args.no_compile else [False, True]):
                    for fused in ([False] if n < 2 else [False, True]):  # fusing needs two streams
                        out.append(Case(expert, "small", batch, n, fused, compiled))
    if not args.no_full:
        for expert in args.experts:
            for n in (0, 2):
                for fused in ([False] if n < 2 else [p == "fused" for p in args.full_paths]):
                    out.append(Case(expert, "full", 1, n, fused, False))
    return out


def sample_flops(model, batch, cached: bool) -> int:
    """FLOPs of one ``sample()`` (observe + every denoising step), with the memory K/V cache or
    without it (``cache_static=False``)."""
    counter = FlopCounterMode(display=False)
    with counter:
        model.sample(batch, cache_static=cached)
    return counter.get_total_flops()


def warn_if_busy(console: Console) -> float:
    """The 1-minute load average, with a warning above 0.5: timings from a busy machine are not fit to publish."""
    load = os.getloadavg()[0]
    if load > 0.5:
        console.print(f"[bold red]warning:[/] load average {load:.2f} > 0.5: the machine is busy, these timings "
                      "are not fit to publish")
    return load


def time_interleaved(cases, repeats: int, full_repeats: int, console: Console) -> None:
    """``repeats`` rounds of one chunk of every case (``.run()``, ms appended to ``.times``), in a
    shuffled order per round so a slow spell hits all cases alike; full-size cases only in the
    first ``full_repeats`` rounds."""
    rng = random.Random(0)
    with console.status("timing (interleaved rounds)..."):
        for r in range(repeats):
            order = [c for c in cases if c.size != "full" or r < full_repeats]
            rng.shuffle(order)
            for c in order:
                t0 = time.perf_counter()
                c.run()
                c.times.append((time.perf_counter() - t0) * 1e3)


def memory_kv_cases(args, emb, meta: bool, full_streams=None):
    """The --kv-* cases: (size, h_t source, S, streams, model, batch) for gr00t_n15 at batch 1,
    small (and full unless --no-full) size, the lowdim h_t and a VLM-sized one of --kv-tokens.
    full_streams: the stream counts at full size (default: --streams)."""
    sizes = ["small"] + ([] if args.no_full else ["full"])
    for size in sizes:
        for backbone, kwargs, tokens in (("lowdim", {"env_dim": 12}, None), ("cached", {}, args.kv_tokens)):
            for n in (full_streams or args.streams) if size == "full" else args.streams:
                torch.manual_seed(0)
                with torch.device("meta") if meta else nullcontext():
                    model = build_policy(emb, list(STREAMS[:n]), expert="gr00t_n15", size=size, backbone=backbone,
                                         backbone_kwargs=kwargs).eval()
                batch = example_batch(model, 1, context_tokens=tokens or 256,
                                      generator=None if meta else torch.Generator().manual_seed(0))
                yield size, backbone, int(model.observation(batch).features.shape[1]), n, model, batch


def memory_kv_flops(args, emb, console: Console) -> None:
    """--kv-flops: the table of sample() FLOPs with and without the memory K/V cache (no timing)."""
    table = Table(title="FLOPs of one sample() (gr00t_n15, batch 1, counted on the meta device)")
    for col in ("size", "h_t", "S", "streams", "no cache", "cache", "saved", "uncached / cached"):
        table.add_column(col, justify="left" if col in ("size", "h_t") else "right")
    rows = []
    with console.status("counting FLOPs..."):
        for size, backbone, S, n, model, batch in memory_kv_cases(args, emb, meta=True):
            without, with_ = sample_flops(model, batch, False), sample_flops(model, batch, True)
            rows.append({"size": size, "backbone": backbone, "S": S, "streams": n, "flops_uncached": without,
                         "flops_cached": with_, "saved": 1 - with_ / without})
            table.add_row(size, backbone, str(S), f"+{n}" if n else "bare", f"{without / 1e9:.3f} G",
                          f"{with_ / 1e9:.3f} G", f"{100 * (1 - with_ / without):.1f} %", f"{without / with_:.2f}")
    console.print(table)
    print("| size | h_t | S | streams | GFLOP no cache | GFLOP cache | saved | no cache / cache |\n|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['size']} | {r['backbone']} | {r['S']} | {'+' + str(r['streams']) if r['streams'] else 'bare'} | "
              f"{r['flops_uncached'] / 1e9:.3f} | {r['flops_cached'] / 1e9:.3f} | {100 * r['saved']:.1f} % | "
              f"{r['flops_uncached'] / r['flops_cached']:.2f} |")
    atomic_write_json(args.kv_out, {"torch": torch.__version__, "rows": rows})
    console.print(f"wrote {args.kv_out}")


def memory_kv_latency(args, emb, console: Console) -> None:
    """--kv-latency: ms per chunk of gr00t_n15 with and without the memory K/V cache, interleaved
    (same model, same batch: ``sample(cache_static=True)`` against ``cache_static=False``)."""
    load = warn_if_busy(console)
    torch.set_num_threads(args.threads)
    cases = []
    with console.status("building and warming up..."):
        for size, backbone, S, n, model, batch in memory_kv_cases(args, emb, meta=False, full_streams=[0, 2]):
            for cached in (False, True):
                run = lambda m=model, b=batch, c=cached: m.sample(b, generator=torch.Generator().manual_seed(0),  # noqa: E731
                                                                    cache_static=c)
                for _ in range(args.warmup):
                    run()
                cases.append(SimpleNamespace(size=size, backbone=backbone, S=S, streams=n, cached=cached, run=run, times=[]))
    time_interleaved(cases, args.repeats, args.full_repeats, console)
    rows = []
    print(f"ms per chunk, gr00t_n15, batch 1, {args.threads} thread(s), median of interleaved rounds "
          f"(load {load:.2f} at start)\n\n| size | h_t | S | streams | ms no cache | ms cache | no cache / cache |\n"
          "|---|---|---|---|---|---|---|")
    for off, on in zip(cases[::2], cases[1::2]):
        a, b = statistics.median(off.times), statistics.median(on.times)
        rows.append({k: getattr(off, k) for k in ("size", "backbone", "S", "streams")} | {"ms_uncached": a, "ms_cached": b})
        print(f"| {off.size} | {off.backbone} | {off.S} | {'+' + str(off.streams) if off.streams else 'bare'} | "
              f"{a:.1f} | {b:.1f} | {a / b:.2f} |")
    atomic_write_json(args.kv_out.with_name("memory_kv_latency.json"),
                      {"torch": torch.__version__, "threads": args.threads, "load_average": load, "rows": rows})


def markdown_table(rows: list[dict], where: str, repeats: int, load: float) -> str:
    """The rows as a markdown table for docs/performance.md."""
    head = ("| expert | size | batch | streams | path | ms/chunk | IQR | x bare | FLOP x bare | latency / FLOP | loop / fused |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|")
    lines = [f"ms per action chunk ({where}, median of {repeats} interleaved rounds, load {load:.2f} at start)", "", head]
    for r in rows:
        speed = "" if r["loop_over_fused"] is None else f"{r['loop_over_fused']:.2f}"
        lines.append(f"| {r['expert']} | {r['size']} | {r['batch']} | {'+' + str(r['streams']) if r['streams'] else 'bare'} | "
                     f"{r['path']} | {r['ms_median']:.1f} | {r['ms_q3'] - r['ms_q1']:.1f} | {r['x_bare']:.2f} | "
                     f"{r['flop_x_bare']:.2f} | {r['x_bare'] / r['flop_x_bare']:.2f} | {speed} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a fast check of the script, not a measurement")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--full-repeats", type=int, default=3, help="rounds for the full-size cases (seconds per chunk on CPU)")
    ap.add_argument("--experts", default="gr00t_n15,pi0")
    ap.add_argument("--batches", default="1,32")
    ap.add_argument("--streams", default="0,1,2,3,4")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--no-full", action="store_true")
    ap.add_argument("--full-paths", default="loop,fused",
                    help="paths of the full-size +2 case (each full-size model is built at once: loop and fused "
                         "together need ~20 GB for gr00t_n15)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/latency.json"))
    ap.add_argument("--kv-flops", action="store_true",
                    help="time nothing: count sample() FLOPs with and without the memory K/V cache (gr00t_n15)")
    ap.add_argument("--kv-latency", action="store_true",
                    help="only time gr00t_n15 sample() with and without the memory K/V cache (interleaved)")
    ap.add_argument("--kv-tokens", type=int, default=256, help="h_t tokens of the VLM-sized rows of --kv-flops")
    ap.add_argument("--kv-out", type=Path, default=Path("benchmarks/results/memory_kv_flops.json"))
    args = ap.parse_args()
    if args.quick:
        args.experts, args.batches, args.streams = "gr00t_n15,pi0", "1", "0,2,4"
        args.no_compile, args.no_full, args.repeats, args.warmup = True, True, 5, 1
    args.experts = args.experts.split(",")
    args.batches = [int(b) for b in args.batches.split(",")]
    args.streams = [int(n) for n in args.streams.split(",")]
    args.full_paths = [p for p in args.full_paths.split(",") if p]
    if not args.full_paths or set(args.full_paths) - {"loop", "fused"}:
        ap.error(f"--full-paths takes loop and/or fused, got {','.join(args.full_paths) or 'nothing'}")
    console = Console(width=None if os.isatty(1) else 170)
    if args.kv_flops or args.kv_latency:
        if args.kv_tokens < 1:
            ap.error(f"--kv-tokens must be >= 1, got {args.kv_tokens}")
        (memory_kv_latency if args.kv_latency else memory_kv_flops)(args, embodiment_with_four_sensors(), console)
        return
    load = warn_if_busy(console)
    torch.set_num_threads(args.threads)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    emb = embodiment_with_four_sensors()
    cases, flop_cache = cases_for(args), {}
    with console.status("building and warming up..."):
        for c in cases:
            build_case(c, emb, device, flop_cache)
            for _ in range(args.warmup):
                c.run()
    time_interleaved(cases, args.repeats, args.full_repeats, console)
    bare = {c.key: c for c in cases if c.streams == 0}
    bare.update({(c.expert, c.size, c.batch, m): c for c in cases if c.streams == 0
                 for m in ("fused", "fused compiled")})  # the bare expert has no fused variant
    where = f"{device.type}" + (", bf16 autocast" if device.type == "cuda" else f", {args.threads} thread(s)")
    table = Table(title=f"ms per action chunk ({where}, median of {args.repeats} interleaved rounds, "
                        f"load {load:.2f} at start)")
    for col in ("expert", "size", "batch", "streams", "path", "ms/chunk", "IQR", "x bare", "FLOP x bare",
                "latency / FLOP ratio", "loop / fused"):
        table.add_column(col, justify="left" if col in ("expert", "size", "path") else "right")
    rows = []
    by_key = {(c.expert, c.size, c.batch, c.streams, c.mode): c for c in cases}
    for c in cases:
        med = statistics.median(c.times)
        q = statistics.quantiles(c.times, n=4) if len(c.times) > 1 else [med, med, med]
        ref = bare[c.key]
        ref_med = statistics.median(ref.times)
        lat_ratio, flop_ratio = med / ref_med, c.flops / ref.flops
        loop = by_key.get((c.expert, c.size, c.batch, c.streams, c.mode.replace("fused", "loop")))
        speedup = statistics.median(loop.times) / med if c.fused and loop is not None else None
        rows.append({"expert": c.expert, "size": c.size, "batch": c.batch, "streams": c.streams, "path": c.mode,
                     "ms_median": med, "ms_q1": q[0], "ms_q3": q[2], "x_bare": lat_ratio, "flop_x_bare": flop_ratio,
                     "flops": c.flops, "loop_over_fused": speedup})
        table.add_row(c.expert, c.size, str(c.batch), f"+{c.streams}" if c.streams else "bare", c.mode,
                      f"{med:.1f}", f"{q[2] - q[0]:.1f}", f"{lat_ratio:.2f}", f"{flop_ratio:.2f}",
                      f"{lat_ratio / flop_ratio:.2f}", "" if speedup is None else f"{speedup:.2f}")
    console.print(table)
    print(markdown_table(rows, where, args.repeats, load))
    atomic_write_json(args.out, {"device": where, "load_average": load, "torch": torch.__version__,
                                 "repeats": args.repeats, "rows": rows})
    console.print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
