"""Every method name of the tables, in one registry read by the package and the workflow.

Three kinds: the coarse methods (``synorim``, ``mean``, ``icp``: per-vertex targets), the
baselines of the paper's Table 2 and their sparse-keypoint forms of Table 4
(``pca_kp<N>``, ``vae_kp<N>``), and our registration variants, which a config names
(``registration.variants``: ``ours``, ``ours_tau50``, ``ours_kp100``, ...) and so are
resolved given its variants' settings. Any of them may carry a noisy scan set of the
robustness study: ``<name>@<noise>`` (``ours@gaussian_2``, ``pca@laplace_3``) is the
method on ``scans/<garment>/test_<noise>.npz``. Torch-free and cheap: the Snakefile
imports it at every start.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

from clothreg.errors import ConfigError

KEYPOINT_SUFFIX = "_kp<N>"  # a name pattern: <N> stands for a keypoint count N >= 1
COARSE_METHODS = ("synorim", "mean", "icp")
REFINED = ("lap_reg", "lap_precond", "arap")  # SyNoRiM's targets refined, no trained model
BASELINE_MODELS = ("pca", "vae", "3dcoded")  # trained by `clothreg train-baseline`
OURS_MODEL = "prior"
SCAN_SET_MARK = "@"  # <name>@<noise>: the method on a noisy scan set
# A noisy scan set's tag (clothreg.scans.noise.noise_name): gaussian_<sigma>, laplace_<b>
NOISE_PATTERN = r"(gaussian|laplace)_[0-9]+(\.[0-9]+)?"
CLEAN_SCANS = "test"


@dataclass(frozen=True)
class Method:
    """What a method name means to the stages and the workflow."""

    name: str
    kind: str  # coarse | baseline | ours
    base: str  # the solver: "vae" of vae_kp100; "ours" of every registration variant
    model: str | None  # the trained model it needs (models/<garment>/<model>/)
    coarse: str | None  # the coarse method whose targets it starts from
    keypoints: int = 0  # N_k ground-truth vertices it sees instead of coarse targets
    scans: str = CLEAN_SCANS  # the scan set it registers: test, or test_<noise>

    @property
    def needs_coarse(self) -> bool:
        return self.coarse is not None

    @property
    def bare(self) -> str:
        """The name without its scan set (``ours`` of ``ours@gaussian_2``)."""
        return self.name.partition(SCAN_SET_MARK)[0]


def on_scans(name: str, noise: str | None) -> str:
    """The method ``name`` on a noisy scan set (``noise``: e.g. gaussian_2; None: clean)."""
    return f"{name}{SCAN_SET_MARK}{noise}" if noise else name


def scan_set_of(name: str) -> str | None:
    """The noise tag of a name (``gaussian_2`` of ``ours@gaussian_2``), None when clean."""
    return name.partition(SCAN_SET_MARK)[2] or None


@dataclass(frozen=True)
class Entry:
    """One row of the registry: a name, or a pattern ending in ``_kp<N>``."""

    pattern: str
    kind: str
    model: str | None = None
    coarse: str | None = None

    @property
    def base(self) -> str:
        return self.pattern.removesuffix(KEYPOINT_SUFFIX)

    @property
    def regex(self) -> str:
        """The names it stands for, as a regex (keypoint counts without leading zeros)."""
        if self.pattern.endswith(KEYPOINT_SUFFIX):
            return re.escape(self.base) + "_kp[1-9][0-9]*"
        return re.escape(self.pattern)

    def match(self, name: str) -> Method | None:
        if not re.fullmatch(self.regex, name):
            return None
        keypoints = int(name.rsplit("_kp", 1)[1]) if name != self.base else 0
        return Method(name, self.kind, self.base, self.model, self.coarse, keypoints)


ENTRIES = (
    Entry("synorim", "coarse", model="synorim"),
    Entry("mean", "coarse"),
    Entry("icp", "coarse"),
    *(Entry(name, "baseline", coarse="synorim") for name in REFINED),
    Entry("pca", "baseline", model="pca", coarse="synorim"),
    Entry("vae", "baseline", model="vae", coarse="synorim"),
    Entry("3dcoded", "baseline", model="3dcoded"),
    Entry("3dcoded_opt", "baseline", model="3dcoded"),
    Entry("pca" + KEYPOINT_SUFFIX, "baseline", model="pca"),  # N ground-truth vertices
    Entry("vae" + KEYPOINT_SUFFIX, "baseline", model="vae"),
)

# The sub-block of `baselines` (clothreg.baselines.settings) each baseline reads, by its
# base name: its jobs get that one (and where it runs: device), so that a change of one
# baseline's settings reruns it alone.
BASELINE_BLOCKS = {**{name: "refine" for name in REFINED}, "pca": "pca", "vae": "vae",
                   "3dcoded": "coded", "3dcoded_opt": "coded"}


def baseline_keys(solver: str) -> tuple[str, str]:
    """The keys of the `baselines` block that a baseline's jobs read (by its base name)."""
    return ("device", BASELINE_BLOCKS[solver])


# The rows of the paper's Table 2 and Table 4 (the `table2`, `table4` targets), in order;
# the ours* rows are registration variants that a config may name.
TABLES = {
    "table2": ("synorim", *REFINED, "3dcoded", "3dcoded_opt", "pca", "vae", "ours"),
    "table4": tuple(f"{m}_kp{n}" for m in ("pca", "vae", "ours") for n in (50, 100, 200)),
}


def name_pattern(kind: str) -> str:
    """A regex matching exactly the registry's names of a kind (coarse or baseline)."""
    return "|".join(entry.regex for entry in ENTRIES if entry.kind == kind)


def table_rows(table: str, variants: Mapping[str, Any] | None = None) -> list[str]:
    """The rows of a paper table that a config can produce: its ours* rows only where the
    config names those variants."""
    return [row for row in TABLES[table] if row in (variants or {}) or registered(row)]


def registered(name: str) -> bool:
    """Whether the registry itself (not a config's variants) knows the name."""
    return any(entry.match(name) for entry in ENTRIES)


def known_names(variants: Mapping[str, Any] | None = None) -> list[str]:
    """The registry's names and patterns, then the given variants' names."""
    return [entry.pattern for entry in ENTRIES] + sorted(variants or {})


def resolve(name: str, variants: Mapping[str, Mapping[str, Any]] | None = None,
            kind: str | None = None, where: str = "method") -> Method:
    """The method a name stands for; ``variants``: each registration variant's settings
    (the config's ``registration.defaults`` overlaid by its own keys)."""
    bare, mark, noise = name.partition(SCAN_SET_MARK)
    if mark:
        if not re.fullmatch(NOISE_PATTERN, noise):
            raise ConfigError(f"{where}: {name!r}: {noise!r} is not a noisy scan set "
                              "(gaussian_<sigma> or laplace_<b>, mm)")
        return replace(resolve(bare, variants, kind, where), name=name,
                       scans=f"{CLEAN_SCANS}_{noise}")
    found = [m for m in (entry.match(name) for entry in ENTRIES) if m]
    if name in (variants or {}):
        if found:
            raise ConfigError(f"registration/variants/{name}: a variant cannot take the name "
                              f"of a {found[0].kind} method")
        found = [_variant(name, variants[name])]
    if not found or (kind and found[0].kind != kind):
        choices = [n for n in known_names(variants) if not kind or _kind_of(n, variants) == kind]
        raise ConfigError(f"{where}: unknown {kind + ' ' if kind else ''}method {name!r}; "
                          f"known: {', '.join(choices)}")
    return found[0]


def _kind_of(name: str, variants: Mapping[str, Any] | None) -> str:
    if name in (variants or {}):
        return "ours"
    return next(entry.kind for entry in ENTRIES if entry.pattern == name)


def _variant(name: str, settings: Mapping[str, Any]) -> Method:
    from clothreg.registration.settings import RegistrationSettings

    default = RegistrationSettings()
    keypoints = int(settings.get("keypoints", default.keypoints))
    coarse = str(settings.get("coarse", default.coarse))
    if coarse not in COARSE_METHODS:
        raise ConfigError(f"registration/variants/{name}: coarse {coarse!r} is not a coarse "
                          f"method ({', '.join(COARSE_METHODS)})")
    # N_k ground-truth keypoints replace the coarse targets (paper Table 4)
    return Method(name, "ours", "ours", OURS_MODEL, None if keypoints else coarse, keypoints)
