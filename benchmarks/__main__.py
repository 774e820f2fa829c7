"""Run all benchmark modules (or those named on the command line) and write the results."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"


def cpu_kind() -> str:
    """The CPU's model and whether it computes bf16 natively: machines of one model name
    differ by that (AVX512-BF16 or AMX against AVX2 only), and the demo's prior and sampler
    take bf16 where it is native, so the same entry is ~2x apart between the two."""
    model = platform.processor() or "unknown CPU"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    try:
        import torch

        from clothreg.prior.model import native_bf16
    except ImportError:
        return model
    return f"{model}, {'native' if native_bf16(torch.device('cpu')) else 'no native'} bf16"


def machine() -> dict:
    gpu = None
    try:
        import torch

        if torch.cuda.is_available():
            gpu = torch.cuda.get_device_name(0)
    except ImportError:
        pass
    return {"cores": os.cpu_count(), "cpu": cpu_kind(), "gpu": gpu,
            "python": platform.python_version(), "platform": platform.platform(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S")}


def run_one(name: str, out: str) -> None:
    """Child process: run one module and dump its entries with this process's peak memory."""
    sys.path.insert(0, str(HERE.parent))
    entries = importlib.import_module(f"benchmarks.{name}").run()
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    for entry in entries:
        entry.setdefault("peak_mem_mb", round(peak_mb, 1))
        entry.setdefault("module", name)
    Path(out).write_text(json.dumps(entries))


def markdown(entries: list[dict], info: dict) -> str:
    lines = [f"# clothreg benchmarks (last run {info['date']})", "",
             f"{info['cores']} cores ({info.get('cpu', 'CPU not recorded')}), GPU: "
             f"{info['gpu'] or 'none'}, Python {info['python']}; each entry says when and on "
             "which CPU it was measured ('not recorded': measured before entries named it).", "",
             "| stage | benchmark | wall (s) | throughput | peak mem (MB) | notes |",
             "|---|---|---:|---:|---:|---|"]
    for e in entries:
        throughput = f"{e['throughput']:.3g} {e.get('unit', '')}" if "throughput" in e else ""
        extra = ", ".join(f"{k}={v}" for k, v in e.items() if k not in
                          {"stage", "name", "wall_s", "throughput", "unit", "peak_mem_mb",
                           "module", "error", "gpu"})
        if "error" in e:
            extra = f"FAILED: {e['error']}"
        wall = f"{e['wall_s']:.3g}" if isinstance(e.get("wall_s"), (int, float)) else ""
        lines.append(f"| {e.get('stage', '')} | {e.get('name', '')} | {wall} | {throughput} | "
                     f"{e.get('peak_mem_mb', '')} | {extra} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks")
    parser.add_argument("modules", nargs="*", help="bench_* module names (default: all)")
    parser.add_argument("--child", nargs=2, metavar=("MODULE", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        run_one(*args.child)
        return 0
    names = args.modules or sorted(p.stem for p in HERE.glob("bench_*.py"))
    info = machine()
    entries: list[dict] = []
    for name in names:
        print(f"== {name}", flush=True)
        with tempfile.NamedTemporaryFile(suffix=".json") as out:
            proc = subprocess.run([sys.executable, "-m", "benchmarks", "--child", name, out.name],
                                  cwd=HERE.parent)
            if proc.returncode == 0:
                entries += json.loads(Path(out.name).read_text())
            else:
                entries.append({"module": name, "name": name, "error": f"exit {proc.returncode}"})
    for entry in entries:
        entry.setdefault("gpu", bool(info["gpu"]))
        entry.setdefault("measured", info["date"])
        entry.setdefault("cpu", info["cpu"])
    RESULTS.mkdir(exist_ok=True)
    from clothreg.atomic import save_json, save_text

    merged = kept_entries(RESULTS / "latest.json", set(names)) + entries
    save_json(RESULTS / "latest.json", {"machine": info, "entries": merged})
    save_text(RESULTS / "latest.md", markdown(merged, info))
    print(markdown(entries, info))
    return 0 if all("error" not in e for e in entries) else 1


def kept_entries(path: Path, rerun: set[str]) -> list[dict]:
    """Entries of the modules not rerun now: running a few modules updates only theirs."""
    if not path.is_file():
        return []
    previous = json.loads(path.read_text())
    date = previous.get("machine", {}).get("date", "")
    # Entries name their own CPU; an older one that does not is marked so, never given the
    # last run's CPU (which may be another machine's).
    return [{"measured": date, "cpu": "not recorded", **e} for e in previous.get("entries", [])
            if e.get("module") not in rerun]


if __name__ == "__main__":
    sys.exit(main())
