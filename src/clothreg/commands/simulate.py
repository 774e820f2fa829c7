"""``clothreg simulate`` and ``clothreg sim-quality``: the embedded simulated dataset."""

from __future__ import annotations

import argparse

from clothreg import tracking
from clothreg.commands.arguments import NONNEGATIVE_INT, add_command, add_shared


def register(sub: argparse._SubParsersAction) -> None:
    sim = add_command(sub, "simulate", run_simulate,
                      "simulate a garment with MuJoCo (embedded dataset)")
    sim.add_argument("--garment", required=True, help="garment name (dataset folder name)")
    sim.add_argument("--pattern", required=True,
                     help="sewing pattern: tshirt1, tshirt2, skirt1 or skirt2 (with --template: "
                          "the pattern whose cloth the template is made of)")
    sim.add_argument("--template", help="simulate this garment mesh (OBJ with UVs, mm) as given "
                                        "instead of the sewn pattern")
    source = sim.add_mutually_exclusive_group()
    source.add_argument("--config", help="workflow config YAML; its `simulation` block is used")
    source.add_argument("--settings", metavar="JSON", help="the `simulation` block as JSON")
    sim.add_argument("--seed", type=NONNEGATIVE_INT,
                     help="seed (default: the config's `seed`, else 0)")
    sim.add_argument("--out", required=True, help="output garment folder")
    add_shared(sim, "no-progress", "overwrite")

    qual = add_command(sub, "sim-quality", run_quality, "quality report of a simulated garment",
                       fills_folder="out")
    qual.add_argument("--data", required=True, help="simulated garment folder")
    qual.add_argument("--out", required=True, help="output folder")
    add_shared(qual, "garment")


def _settings(args: argparse.Namespace):
    """The `simulation` block of --config or --settings, and the seed."""
    from clothreg.sim.settings import SimulationSettings

    if args.config:
        from clothreg.config import load_config

        config = load_config(args.config)
        settings = SimulationSettings.from_dict(config.get("simulation", {}),
                                                f"{args.config}: simulation")
        seed = config.get("seed", 0)
    else:
        settings, seed = SimulationSettings.from_json(args.settings), 0
    return settings, seed if args.seed is None else args.seed


def run_simulate(args: argparse.Namespace) -> None:
    """Sew a garment from its pattern (or take the user's --template and fit the mannequin
    into it), dress the mannequin, play the motion clips on every subject with MuJoCo and
    write the garment folder in the clothreg dataset format (millimetres)."""
    import time

    from clothreg.atomic import check_output_dir
    from clothreg.dataset import write_garment
    from clothreg.sim.simulate import resolve_settings, simulate

    settings, seed = _settings(args)
    resolved = resolve_settings(settings, args.pattern)  # fails before any work
    if args.template:
        from clothreg.sim.user_template import load_user_template

        load_user_template(args.template)
    check_output_dir(args.out, overwrite=args.overwrite)
    start = time.perf_counter()
    result = simulate(args.garment, args.pattern, settings, seed, progress=not args.no_progress,
                      template=args.template)
    seconds = time.perf_counter() - start
    # As sim.simulate.write_simulation, with the user's --overwrite.
    write_garment(args.out, result.data, extra=result.extras(), overwrite=args.overwrite)
    params = {"pattern": args.pattern, "template": args.template, "seed": seed,
              **{k: v for k, v in resolved.items() if k not in ("clips", "kind")}}
    with tracking.start_run("simulate", args.garment, params=params) as mlflow:
        mlflow.log_metrics({"frames": len(result.data.vertices),
                            "vertices": result.data.template.n_vertices,
                            "wedges": result.data.template.n_wedges, "seconds": seconds})


def run_quality(args: argparse.Namespace) -> None:
    """Edge strain, body penetration, frame-to-frame jumps and wrinkle measure of a
    simulated garment folder; writes quality.parquet, frames.parquet, summary.json and PNG
    renders."""
    from clothreg.sim.quality import write_quality

    summary = write_quality(args.data, args.out)
    overall = summary.iloc[-1]
    with tracking.start_run("sim_quality", args.garment, params={"data": args.data}) as mlflow:
        mlflow.log_metrics({k: float(overall[k]) for k in (
            "max_strain", "median_strain", "inside_share", "max_jump_mm",
            "mean_dihedral_deg", "wrinkle_vs_rest", "wrinkle_vs_template")})
