"""A paving of the search box into INSIDE / UNDECIDED / OUTSIDE boxes.

Boxes are arrays of shape (K, 2, 2) = [box, dim, (lo, hi)]. INSIDE boxes are
proven to lie in the follow set, OUTSIDE boxes proven out of it; the follow set
is bracketed by ∪ INSIDE ⊂ 𝕐 ⊂ ∪ INSIDE ∪ UNDECIDED.

Files: one ``.npz`` holding the three arrays and a JSON manifest (as UTF-8
bytes); loading never unpickles (``allow_pickle=False``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from .raster import BoxIndex

__all__ = ["Paving", "SampledCheck", "PAVING_FORMAT"]

PAVING_FORMAT = "followset.paving/1"

COLORS = {"inside": "#3cb44b", "outside": "#f58231", "undecided": "#ffe119", "obstacle": "#7b2cbf"}


def _areas(boxes: np.ndarray) -> float:
    if len(boxes) == 0:
        return 0.0
    return float(np.prod(boxes[:, :, 1] - boxes[:, :, 0], axis=1).sum())


def arrays_digest(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over the named arrays (name, dtype, shape, bytes), in name order."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


@dataclasses.dataclass(frozen=True)
class SampledCheck:
    """Result of :meth:`Paving.validate`."""

    status: str                        # "VALIDATED" | "VIOLATED" | "UNKNOWN"
    verdicts: np.ndarray               # per sample: 2 INSIDE, 1 UNDECIDED, 0 OUTSIDE
    first_violation_time: float | None
    first_unknown_time: float | None

    def __bool__(self):
        return self.status == "VALIDATED"


@dataclasses.dataclass
class Paving:
    box: np.ndarray
    eps: float
    inside: np.ndarray
    undecided: np.ndarray
    outside: np.ndarray
    field: Any = None
    robot: Any = None
    constraints: tuple = ()
    stats: dict = dataclasses.field(default_factory=dict)
    #: tracking-error bound (e_max [m/s], ed_max [m/s²]) of a robust follow set
    #: (:func:`followset.follow_set` ``error``); None: on the follow manifold
    error: tuple | None = None

    # ------------------------------------------------------------- summary
    @property
    def inside_area(self) -> float:
        return _areas(self.inside)

    @property
    def undecided_area(self) -> float:
        return _areas(self.undecided)

    @property
    def outside_area(self) -> float:
        return _areas(self.outside)

    @property
    def total_area(self) -> float:
        return float(np.prod(self.box[:, 1] - self.box[:, 0]))

    def summary(self) -> dict:
        return {
            "eps": self.eps,
            **({"error": list(self.error)} if self.error is not None else {}),
            "boxes": {"inside": len(self.inside), "undecided": len(self.undecided),
                      "outside": len(self.outside)},
            "area": {"inside": self.inside_area, "undecided": self.undecided_area,
                     "outside": self.outside_area, "total": self.total_area},
            **{k: v for k, v in self.stats.items()},
        }

    def __repr__(self):
        return (f"Paving(eps={self.eps}, inside={len(self.inside)} boxes / {self.inside_area:.4g} m², "
                f"undecided={len(self.undecided)} / {self.undecided_area:.4g} m², "
                f"outside={len(self.outside)} / {self.outside_area:.4g} m²)")

    # ------------------------------------------------------------- queries
    def contains(self, points) -> np.ndarray:
        """True where a point lies in a (closed) INSIDE box: proven in the follow set."""
        return BoxIndex.of(self, "inside").contains(points)

    def classify(self, points) -> np.ndarray:
        """Verdict per point: 2 INSIDE, 0 OUTSIDE, 1 UNDECIDED or outside the search box."""
        pts = np.asarray(points, dtype=float)
        out = np.full(pts.shape[:-1], 1, dtype=np.int8)
        out[BoxIndex.of(self, "outside").contains(pts)] = 0
        out[BoxIndex.of(self, "inside").contains(pts)] = 2
        return out

    def validate(self, points, times=None) -> "SampledCheck":
        """Check a sampled trajectory (e.g. a planner's output) against the paving.

        ``points`` (T, 2) trailer positions, ``times`` (T,) their time stamps
        (default 0, 1, 2, ...). VALIDATED: every sample lies in an INSIDE box;
        VIOLATED: some sample lies in an OUTSIDE box (``first_violation_time``);
        otherwise UNKNOWN (``first_unknown_time``). This speaks of the samples
        only: for a guarantee between them, use
        :func:`followset.validated.validate_trajectory`, which encloses the flow.
        """
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise ValueError(f"validate: parameter 'points' must have shape (T, 2), got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            bad = int(np.nonzero(~np.all(np.isfinite(pts), axis=1))[0][0])
            raise ValueError(f"validate: parameter 'points' has a non-finite sample at index {bad}: "
                             f"{pts[bad].tolist()}")
        t = np.arange(len(pts), dtype=float) if times is None else np.asarray(times, dtype=float)
        if t.shape != (len(pts),) or not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0):
            raise ValueError(f"validate: parameter 'times' must be {len(pts)} finite non-decreasing "
                             f"time stamps, got shape {t.shape}")
        verdicts = self.classify(pts)
        out = np.nonzero(verdicts == 0)[0]
        und = np.nonzero(verdicts == 1)[0]
        status = "VIOLATED" if out.size else ("UNKNOWN" if und.size else "VALIDATED")
        return SampledCheck(status, verdicts, float(t[out[0]]) if out.size else None,
                            float(t[und[0]]) if und.size else None)

    # ------------------------------------------------------------- files
    def manifest(self) -> dict:
        from . import __version__
        return {
            "format": PAVING_FORMAT,
            "followset_version": __version__,
            "numpy_version": np.__version__,
            "box": self.box.tolist(),
            "eps": self.eps,
            "field": self.field.to_dict() if self.field is not None else None,
            "robot": self.robot.to_dict() if self.robot is not None else None,
            "constraints": [c.to_dict() for c in self.constraints],
            "stats": self.stats,
            "arrays_sha256": arrays_digest(self._arrays()),
            # only when set: a nominal paving's manifest (and hash) is as before the key existed
            **({"error": list(self.error)} if self.error is not None else {}),
        }

    def _arrays(self) -> dict[str, np.ndarray]:
        return {"inside": np.asarray(self.inside, float), "undecided": np.asarray(self.undecided, float),
                "outside": np.asarray(self.outside, float)}

    def save(self, path) -> Path:
        """Write the paving to ``path`` (``.npz`` appended if missing) atomically; returns the path.

        A failing write (disk full, a file-size limit) leaves an existing file
        unchanged and no partial or temporary file
        (:class:`followset.atomic.AtomicWriteError`, an ``OSError``).
        """
        from .atomic import atomic_write
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(path.suffix + ".npz") if path.suffix else path.with_suffix(".npz")
        man = json.dumps(self.manifest(), sort_keys=True).encode()
        arrays = self._arrays()
        return atomic_write(path, lambda fh: np.savez_compressed(fh, manifest=np.frombuffer(man, dtype=np.uint8),
                                                                 **arrays))

    @classmethod
    def load(cls, path) -> "Paving":
        from .constraints import constraint_from_dict
        from .enclosure import check_error
        from .fields import field_from_dict
        from .robot import TankTrailer
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = {"manifest", "inside", "undecided", "outside"} - set(data.files)
                if missing:
                    raise ValueError(f"{path}: not a paving file, missing {sorted(missing)}")
                try:
                    man = json.loads(bytes(data["manifest"]).decode())
                except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                    raise ValueError(f"{path}: manifest is not valid JSON ({exc})") from exc
                arrays = {k: data[k] for k in ("inside", "undecided", "outside")}
        except (EOFError, zlib.error, zipfile.BadZipFile) as exc:        # a corrupt file: never a traceback
            raise ValueError(f"{path}: unreadable paving file ({type(exc).__name__}: {exc})") from exc
        if man.get("format") != PAVING_FORMAT:
            raise ValueError(f"{path}: format {man.get('format')!r}, expected {PAVING_FORMAT!r}")
        for k, a in arrays.items():
            if a.dtype != np.float64 or a.ndim != 3 or a.shape[1:] != (2, 2):
                raise ValueError(f"{path}: array {k!r} must be float64 of shape (K, 2, 2), "
                                 f"got {a.dtype} {a.shape}")
        digest = arrays_digest(arrays)
        if digest != man.get("arrays_sha256"):
            raise ValueError(f"{path}: arrays do not match the manifest's arrays_sha256 "
                             f"(file altered or corrupt)")
        return cls(box=np.asarray(man["box"], float), eps=float(man["eps"]), **arrays,
                   field=field_from_dict(man["field"]) if man.get("field") else None,
                   robot=TankTrailer.from_dict(man["robot"]) if man.get("robot") else None,
                   constraints=tuple(constraint_from_dict(c) for c in man.get("constraints", [])),
                   stats=man.get("stats", {}), error=check_error(man.get("error"), f"{path}: manifest"))

    # ------------------------------------------------------------- figure
    def plot(self, ax=None, show_outside: bool = True, obstacles: bool = True, title: str | None = None,
             legend: bool = True):
        """Draw the paving as in the paper's Fig. 11/12 and return the axes."""
        import matplotlib.pyplot as plt
        from matplotlib.collections import PolyCollection
        from matplotlib.patches import Patch, Polygon

        if ax is None:
            _, ax = plt.subplots(figsize=(7, 7))
        layers = [("undecided", self.undecided), ("inside", self.inside)]
        if show_outside:
            layers.insert(0, ("outside", self.outside))
        for name, boxes in layers:
            if len(boxes) == 0:
                continue
            x0, x1 = boxes[:, 0, 0], boxes[:, 0, 1]
            y0, y1 = boxes[:, 1, 0], boxes[:, 1, 1]
            verts = np.stack([np.stack([x0, y0], 1), np.stack([x1, y0], 1),
                              np.stack([x1, y1], 1), np.stack([x0, y1], 1)], axis=1)
            ax.add_collection(PolyCollection(verts, facecolors=COLORS[name], edgecolors="none",
                                             linewidths=0, antialiased=False))
        handles = [Patch(color=COLORS["inside"], label="INSIDE (proven safe)"),
                   Patch(color=COLORS["undecided"], label="UNDECIDED"),
                   Patch(color=COLORS["outside"], label="OUTSIDE (proven unsafe)")]
        if obstacles:
            for c in self.constraints:
                for poly in getattr(c, "polygons", ()):
                    ax.add_patch(Polygon(poly, closed=True, facecolor=COLORS["obstacle"],
                                         edgecolor="black", linewidth=0.8, zorder=3))
            if any(getattr(c, "polygons", ()) for c in self.constraints):
                handles.append(Patch(color=COLORS["obstacle"], label="obstacle"))
        ax.set_xlim(self.box[0])
        ax.set_ylim(self.box[1])
        ax.set_aspect("equal")
        ax.set_xlabel("$y_1$ [m]")
        ax.set_ylabel("$y_2$ [m]")
        if title:
            ax.set_title(title)
        if legend:
            ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.9)
        return ax
