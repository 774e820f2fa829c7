"""A user's scans registered with a garment bundle: one scan, a folder or a glob (a sequence).

Per scan, the whole method: rigid alignment of the mean shape (ICP), early-stage targets
(SyNoRiM of the bundle, as ``infer-coarse`` makes them; a mesh; sparse keypoints; or
none), then the multi-stage guided sampler with the bundle's settings. Written per scan
``<name>.obj`` (the template's UV wedges) and ``<name>.ply``, in the scan's coordinates,
and one row of ``frames.parquet``: fit residuals, seconds and the failed-fit flag.
Scans whose two meshes and row exist are skipped, so a killed sequence resumes: in the
output folder when it exists, else in the ``.<name>.partial`` folder a new output fills;
either only under the bundle, settings and options its scans were registered with.
"""

from __future__ import annotations

import contextlib
import glob
import os
import re
import shutil
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from clothreg.atomic import (
    OUTPUT_MARKER,
    atomic_path,
    check_output_dir,
    open_output_dir,
    save_parquet,
    save_text,
)
from clothreg.errors import ClothregWarning, ConfigError, InputError
from clothreg.io.model_folder import fingerprint
from clothreg.io.obj import write_obj
from clothreg.io.read import read_parquet, reading
from clothreg.registration.inputs import MESH_SCAN_SUFFIXES, read_scan, read_targets
from clothreg.registration.pipeline import register_frames
from clothreg.registration.placement import AlignedScan, align_scan
from clothreg.registration.residuals import FitThresholds, fit_check, fit_problem
from clothreg.registration.settings import RegistrationSettings

# What a folder of scans lists; a mesh (MESH_SCAN_SUFFIXES) is read when named or globbed,
# so that a capture folder's template.obj beside its PLY scans is not taken for one.
SCAN_SUFFIXES = (".ply", ".pcd", ".xyz", ".xyzn", ".pts")
TABLE_FILE = "frames.parquet"
RESUME_FILE = ".clothreg-resume"  # the key (bundle, settings, options) of a folder's scans
COLUMNS = ["frame", "name", "scan", "p2p_rms_mm", "within_5mm", "extent_ratio", "seconds",
           "coarse_seconds", "sampler_seconds", "failed", "problem"]
COARSE_CHOICES = ("synorim", "none")


@dataclass(frozen=True)
class ScanOptions:
    """How ``register --model`` treats a sequence (see the CLI's help)."""

    coarse: str = "synorim"  # synorim | none | path of a mesh in the template's topology
    keypoints: str | None = None  # CSV: vertex, x, y, z [, scan]
    align: bool = True
    # At most this many re-placements of the scan from SyNoRiM's targets (settle_alignment).
    align_iterations: int = 10
    seed: int = 0
    overwrite: bool = False
    progress: bool = True
    thresholds: FitThresholds = field(default_factory=FitThresholds)


def _natural(path: Path) -> list:
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", path.name)]


def _mesh_hint(folder: Path) -> str:
    """How to register the meshes of a folder that lists no scans, if it holds some."""
    meshes = sorted({p.suffix.lower() for p in folder.iterdir()
                     if p.is_file() and p.suffix.lower() in MESH_SCAN_SUFFIXES})
    if not meshes:
        return ""
    return f"; to register its meshes, name or glob them: --scan '{folder / '*'}{meshes[0]}'"


def scan_files(specs: Sequence[str | os.PathLike[str]]) -> list[Path]:
    """The scans of ``--scan`` values (files, folders, globs), each group in natural order."""
    files: list[Path] = []
    for spec in map(str, specs):
        path = Path(spec)
        if path.is_dir():
            found = [p for p in path.iterdir() if p.is_file()
                     and p.suffix.lower() in SCAN_SUFFIXES]
            if not found:
                raise InputError(f"{path}: no scan files ({', '.join(SCAN_SUFFIXES)}) in it"
                                 f"{_mesh_hint(path)}")
        elif path.is_file():
            if path.suffix.lower() not in (*SCAN_SUFFIXES, *MESH_SCAN_SUFFIXES):
                raise InputError(f"{path}: not a scan file (expected "
                                 f"{', '.join((*SCAN_SUFFIXES, *MESH_SCAN_SUFFIXES))})")
            found = [path]
        elif glob.has_magic(spec):
            found = [Path(p) for p in glob.glob(spec) if Path(p).is_file()]
            if not found:
                raise InputError(f"{spec}: no scan file matches")
        else:
            raise InputError(f"{spec}: no such scan file or folder")
        files += sorted(found, key=_natural)
    names = [p.stem for p in files]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise InputError(f"{twice[0]}: two scans of this name would write the same mesh")
    return files


def scan_inputs(specs: Sequence[str | os.PathLike[str]], files: list[Path]) -> tuple[Path, ...]:
    """What an output must keep clear of: every scan ``scan_files`` found for ``specs``
    (a glob's and a folder's too, not only the paths given) and every folder named."""
    return (*files, *(Path(spec) for spec in specs if Path(spec).is_dir()))


def read_keypoints(path: str | os.PathLike[str], names: list[str],
                   n_vertices: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Vertex ids [K] and positions [K, 3] per scan name of a keypoint CSV (vertex, x, y, z,
    and ``scan`` when they differ per scan; every scan tracks the same vertices)."""
    with reading(path, "keypoints"):
        table = pd.read_csv(path)
    missing = [c for c in ("vertex", "x", "y", "z") if c not in table.columns]
    if missing:
        raise InputError(f"{path}: keypoint table lacks columns {missing}")
    if "scan" not in table.columns:
        table = pd.concat([table.assign(scan=n) for n in names], ignore_index=True)
    table["scan"] = table["scan"].astype(str).map(lambda s: Path(s).stem)
    vertex = pd.to_numeric(table["vertex"], errors="coerce")
    if (vertex.isna().any() or (vertex % 1 != 0).any()
            or not vertex.between(0, n_vertices - 1).all()):
        raise InputError(f"{path}: vertex ids must be integers in [0, {n_vertices - 1}]")
    xyz = table[["x", "y", "z"]].apply(pd.to_numeric, errors="coerce").to_numpy(np.float64)
    if not np.isfinite(xyz).all():
        raise InputError(f"{path}: keypoint positions must be finite numbers (mm)")
    table = table.assign(vertex=vertex.astype(np.int64), x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2])
    indices, positions = None, {}
    for name in names:
        rows = table[table["scan"] == name].sort_values("vertex")
        if rows.empty or rows["vertex"].duplicated().any():
            raise InputError(f"{path}: {'no' if rows.empty else 'duplicated'} keypoints for "
                             f"scan {name}")
        ids = rows["vertex"].to_numpy()
        if indices is not None and not np.array_equal(ids, indices):
            raise InputError(f"{path}: scan {name} tracks other vertices than the first scan")
        indices, positions[name] = ids.copy(), rows[["x", "y", "z"]].to_numpy(np.float64)
    return indices, positions


def previous_rows(out: Path, expected: dict[str, tuple[int, Path]],
                  overwrite: bool) -> pd.DataFrame:
    """Rows of an earlier run, of the same scan file at the same place in the sequence
    (``expected``: name -> frame, file), whose meshes are both there: those are skipped."""
    table_path = out / TABLE_FILE
    if overwrite or not table_path.is_file():
        return pd.DataFrame(columns=COLUMNS)
    table = read_parquet(table_path, "frames table")

    def finished(item: Any) -> bool:
        frame, path = expected.get(item.name, (None, None))
        return (frame == item.frame and Path(item.scan).resolve() == path.resolve()
                and (out / f"{item.name}.obj").is_file()
                and (out / f"{item.name}.ply").is_file())

    done = [finished(item) for item in table.itertuples()]
    return table[np.array(done, dtype=bool)].reset_index(drop=True)


def rejudged(table: pd.DataFrame, thresholds: FitThresholds) -> pd.DataFrame:
    """Reused rows judged by this run's fit rule from their stored residuals: the rule is
    no part of the resume key, so a changed ``--fit-rule`` registers nothing again."""
    problems = [fit_problem({"p2p_rms_mm": item.p2p_rms_mm, "within_5mm": item.within_5mm,
                             "extent_ratio": item.extent_ratio}, thresholds)
                for item in table.itertuples()]
    return table.assign(failed=[p is not None for p in problems],
                        problem=[p or "" for p in problems])


class EarlyTargets:
    """Early-stage targets of one scan in the normalised frame, for the chosen source."""

    def __init__(self, bundle: Any, options: ScanOptions, names: list[str]) -> None:
        from clothreg.coarse.infer import synorim_registrar

        template = bundle.template
        self.mean = template.vertices
        self.indices = None
        self.keypoints: dict[str, np.ndarray] = {}
        self.mesh = None
        self.registrar = None
        if options.keypoints is not None:
            if options.coarse != "none":
                raise ConfigError("--keypoints replaces the coarse targets in the early stage "
                                  "(the paper's tracking application): give --coarse none")
            self.indices, self.keypoints = read_keypoints(options.keypoints, names,
                                                          template.n_vertices)
        elif options.coarse == "synorim":
            self.registrar = synorim_registrar(bundle.synorim, self.mean, template.faces,
                                               bundle.synorim_params, options.seed)
        elif options.coarse != "none":
            self.mesh = read_targets(options.coarse, template.n_vertices)

    @property
    def guided(self) -> bool:
        """Whether the early stage has targets (else point-to-plane guides every step)."""
        return self.registrar is not None or self.mesh is not None or bool(self.keypoints)

    def __call__(self, name: str, scan: AlignedScan, where: str) -> np.ndarray:
        if self.registrar is not None:
            return self.registrar(scan.points, scan.normals, where=where)
        if self.mesh is not None:
            return scan.to_normalized(self.mesh)
        if self.keypoints:
            return scan.to_normalized(self.keypoints[name])
        return self.mean


@dataclass
class Prepared:
    frame: int
    path: Path
    scan: AlignedScan
    world_points: np.ndarray
    early: np.ndarray
    seconds: float
    coarse_seconds: float


def _padded(arrays: list[np.ndarray], seed: int) -> np.ndarray:
    """Stack point sets of unequal size, the smaller ones topped up by a seeded resample."""
    size = max(len(a) for a in arrays)
    rng = np.random.default_rng(seed)
    return np.stack([a if len(a) == size else
                     np.concatenate([a, a[rng.choice(len(a), size - len(a))]]) for a in arrays])


def prepare(frame: int, path: Path, bundle: Any, early: EarlyTargets,
            settings: RegistrationSettings, options: ScanOptions) -> Prepared:
    begin = time.perf_counter()
    points, normals = read_scan(path, settings.max_points, options.seed)
    mean = bundle.template.vertices
    scan = align_scan(mean, points, normals, options.align)
    start = time.perf_counter()
    targets = early(path.stem, scan, where=str(path))
    if options.align and early.registrar is not None:
        scan, targets = settle_alignment(scan, targets, lambda s: early(path.stem, s, str(path)),
                                         mean, options.align_iterations)
    done = time.perf_counter()
    return Prepared(frame, path, scan, points, np.asarray(targets, np.float32), done - begin,
                    done - start)


def settle_alignment(scan: AlignedScan, targets: np.ndarray,
                     register: Callable[[AlignedScan], np.ndarray], mean: np.ndarray,
                     iterations: int, tol_mm: float = 0.5) -> tuple[AlignedScan, np.ndarray]:
    """The scan placed where its coarse registration is Procrustes-aligned to the mean shape:
    how the training frames were normalised. The ICP of the mean shape leaves a posed
    garment degrees off, and SyNoRiM (absolute positions) follows the placement partway,
    so this is repeated until the correction moves no vertex by ``tol_mm`` or more."""
    from clothreg.procrustes import apply_rigid, kabsch

    for _ in range(iterations):
        rotation, translation = kabsch(targets, mean)
        scan = scan.moved(rotation, translation)
        correction = np.linalg.norm(apply_rigid(targets, rotation, translation) - targets,
                                    axis=1).max()
        targets = register(scan)
        if correction < tol_mm:
            break
    return scan, targets


def write_meshes(out: Path, name: str, vertices: np.ndarray, template: Any) -> None:
    import trimesh

    write_obj(out / f"{name}.obj", vertices, template.faces, template.uvs,
              template.face_wedges)
    with atomic_path(out / f"{name}.ply") as tmp:
        trimesh.Trimesh(vertices, template.faces, process=False).export(tmp)


def register_batch(batch: list[Prepared], bundle: Any, early: EarlyTargets,
                   settings: RegistrationSettings, options: ScanOptions,
                   out: Path) -> list[dict[str, Any]]:
    """Guided sampling of a batch of prepared scans; meshes written, one row per scan."""
    seed = options.seed
    vertices, sampler = register_frames(
        bundle.prior, np.array([p.frame for p in batch]),
        _padded([p.scan.points for p in batch], seed),
        _padded([p.scan.normals for p in batch], seed + 1),
        np.stack([p.early for p in batch]), settings, seed, early.indices, progress=False)
    rows = []
    for item, verts, sampler_seconds in zip(batch, vertices, sampler, strict=True):
        begin = time.perf_counter()
        world = item.scan.to_world(verts)
        check = fit_check(item.world_points, world, bundle.template.faces, options.thresholds)
        write_meshes(out, item.path.stem, world, bundle.template)
        seconds = item.seconds + float(sampler_seconds) + time.perf_counter() - begin
        rows.append(row(item.frame, item.path, check=check, seconds=seconds,
                        coarse_seconds=item.coarse_seconds,
                        sampler_seconds=float(sampler_seconds)))
    return rows


def row(frame: int, path: Path, check: dict[str, Any] | None = None,
        problem: str = "", **seconds: float) -> dict[str, Any]:
    """A scan's row: its fit check (:func:`fit_check`), or, for a scan that failed before
    the fit, why."""
    values = check or {"p2p_rms_mm": np.nan, "within_5mm": np.nan, "extent_ratio": np.nan,
                       "failed": True, "problem": problem}
    return {"frame": frame, "name": path.stem, "scan": str(path), **values,
            **{k: seconds.get(k, np.nan) for k in ("seconds", "coarse_seconds",
                                                   "sampler_seconds")}}


def scans_markdown(table: pd.DataFrame) -> str:
    """The frames table of registered scans as the report shows it: a failed fit flagged
    with its problem (the report cannot show the parquet table, a binary file). Without
    the seconds, which frames.parquet keeps: a rerun of the same run gives the same file."""
    lines = ["# Your scans, registered", "",
             "| scan | point-to-plane RMS (mm) | within 5 mm | size ratio | fit |",
             "|---|---:|---:|---:|---|"]
    for scan in table.itertuples():
        fit = f"**failed**: {scan.problem}" if scan.failed else "ok"
        lines.append(f"| {scan.name} | {scan.p2p_rms_mm:.2f} | {scan.within_5mm:.0%} | "
                     f"{scan.extent_ratio:.2f} | {fit} |")
    failed = int(table["failed"].sum())
    return "\n".join([*lines, "", f"{len(table)} scans, {failed} failed fits."]) + "\n"


def resume_key(bundle: Any, settings: RegistrationSettings, options: ScanOptions) -> str:
    """What every scan's result depends on besides its file and place in the sequence
    (``previous_rows`` checks those): a folder's scans are reused only under it."""
    kept = {k: v for k, v in asdict(options).items()
            if k not in ("overwrite", "progress", "thresholds")}
    # bundle.json holds the SHA-256 of every model file: a bundle exported again in place
    # is another bundle, and a copy of it elsewhere (moved, on another disk) the same one.
    return fingerprint(bundle_meta=bundle.meta, settings=settings.to_dict(), options=kept)


def partial_folder(final: Path, key: str) -> Path:
    """The folder a new output fills, ``.<name>.partial`` beside it, renamed onto it once
    every scan is done: the output then appears whole or not at all, so a workflow that
    lost the job reruns it (Snakemake misses an interrupted job behind a checkpoint), and
    the rerun resumes the scans the killed one finished when ``key`` is unchanged."""
    partial = final.with_name(f".{final.name}.partial")
    if saved_key(partial) == key:
        return partial
    if (partial / OUTPUT_MARKER).is_file():  # another run's: its scans do not count here
        shutil.rmtree(partial)
    partial = open_output_dir(partial)
    save_text(partial / RESUME_FILE, key + "\n")
    return partial


def saved_key(folder: Path) -> str | None:
    """The key of the scans in an output folder clothreg made (None: none, or not ours)."""
    path = folder / RESUME_FILE
    marked = (folder / OUTPUT_MARKER).is_file()
    return path.read_text().strip() if marked and path.is_file() else None


def reopen_finished(final: Path, key: str, inputs: tuple[str | os.PathLike[str] | None, ...],
                    overwrite: bool) -> Path:
    """An existing output folder, resumed in place; one whose scans were registered under
    another bundle, settings or options is refused (its results would be mixed with
    these), unless ``overwrite`` registers every scan again."""
    earlier = saved_key(final)
    if earlier not in (None, key) and not overwrite:
        raise ConfigError(f"{final}: its scans were registered with another bundle, "
                          "settings or options; give another --out, or --overwrite to "
                          "register every scan again")
    out = open_output_dir(final, inputs=inputs, overwrite=overwrite)
    if earlier != key:
        save_text(out / RESUME_FILE, key + "\n")
    return out


def register_sequence(bundle: Any, files: list[Path], out_dir: str | os.PathLike[str],
                   settings: RegistrationSettings, options: ScanOptions,
                   first_frame: int = 0) -> pd.DataFrame:
    """Register every scan of ``files`` in order into ``out_dir``; returns the frame table.

    Scan i is frame ``first_frame + i`` of the sequence (its noise seed: a shard gives
    the results of the whole sequence).
    """
    inputs = (bundle.path, *files, options.keypoints)
    final = Path(out_dir)
    staged = not final.exists()
    key = resume_key(bundle, settings, options)
    if staged:
        check_output_dir(final, inputs, overwrite=options.overwrite)
        out = partial_folder(final, key)
    else:  # a folder of an earlier run: resumed in place
        out = reopen_finished(final, key, inputs, options.overwrite)
    with removed_if_unused(out if staged else None):
        table = _register_into(out, bundle, files, settings, options, first_frame)
    if staged:
        os.replace(out, final)
    for item in table[table["failed"]].itertuples():
        # a scan that failed before the fit (unreadable, no points) has no residual
        what = "not registered" if np.isnan(item.p2p_rms_mm) else "failed fit"
        warnings.warn(f"{item.scan}: {what}: {item.problem}", ClothregWarning, stacklevel=2)
    return table


@contextlib.contextmanager
def removed_if_unused(partial: Path | None) -> Iterator[None]:
    """The ``.<name>.partial`` folder (made, or reused, by :func:`partial_folder`: ours) is
    removed when the run fails before a scan was registered into it (a bad --coarse or
    --keypoints): it then holds the marker and the resume key only."""
    try:
        yield
    except BaseException:
        if partial is not None and {e.name for e in partial.iterdir()} <= {OUTPUT_MARKER,
                                                                           RESUME_FILE}:
            shutil.rmtree(partial)
        raise


def _register_into(out: Path, bundle: Any, files: list[Path], settings: RegistrationSettings,
                   options: ScanOptions, first_frame: int) -> pd.DataFrame:
    """Register the scans not yet done into ``out``; returns the frame table of all."""
    early = EarlyTargets(bundle, options, [p.stem for p in files])
    if not early.guided:  # no coarse stage: point-to-plane at every step (the τ = S row)
        settings = replace(settings, tau=settings.sample_steps)
    places = {p.stem: (first_frame + i, p) for i, p in enumerate(files)}
    table = rejudged(previous_rows(out, places, options.overwrite), options.thresholds)
    done = set(table["name"])
    pending = [place for name, place in places.items() if name not in done]
    rows = table.to_dict("records")
    bar = tqdm(total=len(files), initial=len(files) - len(pending), desc="register",
               unit="scan", disable=not options.progress)
    for start in range(0, len(pending), settings.batch_frames):
        batch = []
        for frame, path in pending[start:start + settings.batch_frames]:
            try:
                batch.append(prepare(frame, path, bundle, early, settings, options))
            except InputError as exc:  # an unreadable or degenerate scan fails alone
                rows.append(row(frame, path, problem=str(exc)))
        if batch:
            rows += register_batch(batch, bundle, early, settings, options, out)
        table = pd.DataFrame(rows, columns=COLUMNS).sort_values("frame", kind="stable")
        save_parquet(out / TABLE_FILE, table.reset_index(drop=True))
        bar.update(len(pending[start:start + settings.batch_frames]))
    bar.close()
    table = pd.DataFrame(rows, columns=COLUMNS).sort_values("frame").reset_index(drop=True)
    save_parquet(out / TABLE_FILE, table)
    return table
