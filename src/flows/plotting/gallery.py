"""A gallery of scenes: which to keep while scenes stream past (all, given ids, the worst k, a random k),
then one PNG per scene (`scene_figure`) with a JSON and Markdown index."""

from __future__ import annotations

import heapq
import io
import json
import math
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from flows.io.atomic import atomic_write, atomic_write_text
from flows.plotting.scene import scene_figure, target_panels
from flows.plotting.view import SceneView, target_errors

RANK_BY = ("minFDE", "minADE")


@dataclass
class Entry:
    """One gallery scene: its errors (mean over its targets with ground truth) and its view."""

    scenario_id: str
    targets: int
    minADE: float
    minFDE: float
    view: SceneView = field(repr=False)
    file: str | None = None

    def record(self) -> dict:
        """The JSON/Markdown row of the scene."""
        clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                 for k, v in (("minADE", self.minADE), ("minFDE", self.minFDE))}
        return {"scenario_id": self.scenario_id, "targets": self.targets, **clean, "file": self.file}


def entry_of(view: SceneView) -> Entry:
    """A scene's gallery entry (its mean minADE / minFDE over targets; NaN when no target has ground truth)."""
    ade, fde = target_errors(view)
    return Entry(view.scenario_id, view.num_targets, _mean(ade), _mean(fde), view)


def _mean(values: np.ndarray) -> float:
    return float(np.nanmean(values)) if np.isfinite(values).any() else math.nan


class Selection:
    """Keeps, of the scenes offered one by one: the `worst_k` by `rank_by`, a seeded uniform sample of `random_k`,
    the scenes named in `ids`, or every scene (`everything`); memory is bounded by what it keeps."""

    def __init__(self, ids: Iterable[str] = (), everything: bool = False, worst_k: int = 0, random_k: int = 0,
                 rank_by: str = "minFDE", seed: int = 0) -> None:
        if rank_by not in RANK_BY:
            raise ValueError(f"rank by {rank_by!r}: expected one of {', '.join(RANK_BY)}")
        for name, k in (("worst k", worst_k), ("random k", random_k)):
            if k < 0:
                raise ValueError(f"{name} must be >= 0, got {k}")
        self.ids, self.everything = list(ids), everything
        self.worst_k, self.random_k, self.rank_by = worst_k, random_k, rank_by
        self.rng = np.random.default_rng(seed)
        self._worst: list[tuple[float, int, Entry]] = []
        self._random: list[Entry] = []
        self._named: dict[str, Entry] = {}
        self._all: list[Entry] = []
        self.seen = 0

    def wants(self, scenario_id: str) -> bool:
        """Whether a scene could be kept (lets a caller skip building views of the others)."""
        return self.everything or self.worst_k > 0 or self.random_k > 0 or scenario_id in self.ids

    def offer(self, view: SceneView) -> None:
        """Consider one scene."""
        entry = entry_of(view)
        self.seen += 1
        if self.everything:
            self._all.append(entry)
        if view.scenario_id in self.ids:
            self._named[view.scenario_id] = entry
        score = getattr(entry, self.rank_by)
        if self.worst_k and math.isfinite(score):
            item = (score, -self.seen, entry)  # a tie keeps the earlier scene
            if len(self._worst) < self.worst_k:
                heapq.heappush(self._worst, item)
            elif item > self._worst[0]:
                heapq.heapreplace(self._worst, item)
        if self.random_k:
            # reservoir sampling (Algorithm R): every scene kept with probability random_k / seen
            if len(self._random) < self.random_k:
                self._random.append(entry)
            else:
                j = int(self.rng.integers(self.seen))
                if j < self.random_k:
                    self._random[j] = entry

    def groups(self) -> dict[str, list[Entry]]:
        """{'worst': worst first, 'random': in stream order, 'selected': in `ids` order, 'all': in stream order} (non-empty only)."""
        out = {"worst": [e for _, _, e in sorted(self._worst, reverse=True)],
               "random": self._random, "selected": [self._named[i] for i in self.ids if i in self._named],
               "all": self._all}
        return {k: v for k, v in out.items() if v}

    def missing(self) -> list[str]:
        """Named scenes never offered."""
        return [i for i in self.ids if i not in self._named]


def write_scene_png(entry: Entry, path: str | os.PathLike, title: str | None = None) -> Path:
    """One scene's panels (one per target) as a PNG, written atomically."""
    fig = scene_figure(target_panels([entry.view]), title=title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    with atomic_write(path) as f:
        f.write(buf.getvalue())
    return Path(path)


def write_gallery(groups: dict[str, list[Entry]], out_dir: str | os.PathLike, prefix_groups: bool = False,
                  track: Callable[[Iterable, str], Iterable] | None = None) -> Path:
    """OUT/<scenario_id>.png per scene (OUT/<group>_<i>_<id>.png with `prefix_groups`), OUT/gallery.json and
    OUT/gallery.md listing them in order with their errors; returns gallery.json's path.

    `track(items, what)` may wrap the drawing loop to show progress."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    listing: dict[str, list[dict]] = {group: [] for group in groups}
    todo = [(group, i, entry) for group, entries in groups.items() for i, entry in enumerate(entries, start=1)]
    for group, i, entry in (track or (lambda items, _what: items))(todo, "plot: drawing"):
        name = f"{group}_{i:02d}_{entry.scenario_id}.png" if prefix_groups else f"{entry.scenario_id}.png"
        label = f"{group} #{i}: " if group == "worst" else ""
        write_scene_png(entry, out / name, title=f"{label}scenario {entry.scenario_id}: {entry.targets} targets, "
                                                 f"mean minADE {entry.minADE:.2f} m, mean minFDE {entry.minFDE:.2f} m")
        listing[group].append(replace(entry, file=name).record())  # the entry itself may stand in another group too
    atomic_write_text(out / "gallery.json", json.dumps(listing, indent=2) + "\n")
    lines = ["# Scene gallery", ""]
    for group, rows in listing.items():
        lines += [f"## {group}", "", "| scenario | targets | mean minADE (m) | mean minFDE (m) | image |", "|---|---|---|---|---|"]
        lines += [f"| {r['scenario_id']} | {r['targets']} | {_num(r['minADE'])} | {_num(r['minFDE'])} | [{r['file']}]({r['file']}) |"
                  for r in rows]
        lines.append("")
    atomic_write_text(out / "gallery.md", "\n".join(lines))
    return out / "gallery.json"


def _num(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"
