"""`flows plot`: one scenario to a PNG, galleries (--all, --worst-k, --scenario-id --out-dir) ranked by errors
known by construction; the drawer's panels (target frame, labels, ground truth on top)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.text import Text

from data_prep.scenarios import iter_scenarios
from data_prep.synth.generate import write_synth
from flows.cli import main
from flows.io.predictions import write_predictions
from flows.plotting.scene import draw_target, scene_figure, to_frame
from flows.plotting.view import SceneView, from_scenario, target_errors

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_cli_plot_writes_png(tmp_path, womd_sample_file, metric_cases_dir):
    out = tmp_path / "fig.png"
    rc = main(["plot", "--scenarios", str(womd_sample_file), "--predictions", str(metric_cases_dir / "gt_noisy.npz"),
               "--scenario-id", "637f20cafde22ff8", "--out", str(out)])
    assert rc == 0 and out.read_bytes()[:8] == PNG_MAGIC and out.stat().st_size > 10_000


def test_cli_plot_unknown_scenario(tmp_path, womd_sample_file, metric_cases_dir, capsys):
    rc = main(["plot", "--scenarios", str(womd_sample_file), "--predictions", str(metric_cases_dir / "gt_noisy.npz"),
               "--scenario-id", "nope", "--out", str(tmp_path / "x.png")])
    assert rc == 1 and "no predictions for scenario nope" in capsys.readouterr().err and not (tmp_path / "x.png").exists()


@pytest.fixture(scope="module")
def shifted(tmp_path_factory):
    """3 synthetic scenes; every mode of scene i is its ground truth shifted sideways by OFFSETS[i] metres."""
    tmp = tmp_path_factory.mktemp("gallery")
    (path,) = write_synth(tmp / "synth", 3, seed=3)
    offsets = {}
    rows = {"scenario_id": [], "object_id": [], "trajectory": [], "score": []}
    for (_, scenario), offset in zip(iter_scenarios(path, split="val"), (1.0, 4.0, 2.5), strict=True):
        offsets[scenario.scenario_id] = offset
        for req in scenario.tracks_to_predict:
            track = scenario.tracks[req.track_index]
            future = np.array([[s.center_x, s.center_y] for s in track.states[scenario.current_time_index + 1:]])
            modes = np.repeat(future[None], 6, axis=0) + np.array([0.0, offset])
            modes[1:] += np.arange(1, 6)[:, None, None] * 0.5  # worse modes: the minimum is mode 0's offset
            rows["scenario_id"].append(scenario.scenario_id)
            rows["object_id"].append(track.id)
            rows["trajectory"].append(modes)
            rows["score"].append(np.array([0.5, 0.2, 0.1, 0.1, 0.05, 0.05]))
    pred = tmp / "pred.npz"
    write_predictions(pred, np.array(rows["scenario_id"]), np.array(rows["object_id"]),
                      np.array(rows["trajectory"], dtype=np.float32), np.array(rows["score"], dtype=np.float32))
    return {"tfrecord": path, "pred": pred, "offsets": offsets}


def test_worst_k_gallery_ranks_by_known_error(shifted, tmp_path):
    rc = main(["plot", "--scenarios", str(shifted["tfrecord"]), "--predictions", str(shifted["pred"]),
               "--worst-k", "2", "--out-dir", str(tmp_path)])
    assert rc == 0
    listing = json.loads((tmp_path / "gallery.json").read_text())
    ranked = sorted(shifted["offsets"], key=shifted["offsets"].get, reverse=True)[:2]
    assert [e["scenario_id"] for e in listing["worst"]] == ranked
    for e in listing["worst"]:
        # float32 global coordinates: centimetre rounding at most
        assert e["minFDE"] == pytest.approx(shifted["offsets"][e["scenario_id"]], abs=0.02)
        assert (tmp_path / e["file"]).read_bytes()[:8] == PNG_MAGIC
    assert "| scenario | targets |" in (tmp_path / "gallery.md").read_text()


def test_all_and_named_galleries(shifted, tmp_path):
    assert main(["plot", "--scenarios", str(shifted["tfrecord"]), "--predictions", str(shifted["pred"]), "--all",
                 "--out-dir", str(tmp_path / "all")]) == 0
    assert sorted(p.stem for p in (tmp_path / "all").glob("*.png")) == sorted(shifted["offsets"])
    some = sorted(shifted["offsets"])[::-1][:2]
    assert main(["plot", "--scenarios", str(shifted["tfrecord"]), "--predictions", str(shifted["pred"]),
                 "--scenario-id", *some, "--out-dir", str(tmp_path / "named")]) == 0
    listing = json.loads((tmp_path / "named" / "gallery.json").read_text())
    assert [e["scenario_id"] for e in listing["selected"]] == some


def test_out_needs_one_scenario(shifted, tmp_path, capsys):
    assert main(["plot", "--scenarios", str(shifted["tfrecord"]), "--predictions", str(shifted["pred"]), "--all",
                 "--out", str(tmp_path / "x.png")]) == 1
    assert "--out writes one scene" in capsys.readouterr().err


def _line_view() -> SceneView:
    """One target at (10, 5) heading +90 degrees (north), moving 2 m/s north; a road edge beside it."""
    t = np.arange(1, 81) * 0.1
    gt = np.stack([np.full(80, 10.0), 5.0 + 2.0 * t], -1)
    modes = np.stack([gt + [dx, 0.0] for dx in (0.0, 1.0, -2.0, 3.0, 0.5, -0.5)])  # mode 0 exact
    history = np.stack([np.full(11, 10.0), 5.0 - 2.0 * np.arange(10, -1, -1) * 0.1], -1)
    return SceneView("line", [np.array([[12.0, 0.0], [12.0, 30.0]])], np.array([15]), history[None],
                     np.ones((1, 11), bool), np.array([[10.0, 5.0, np.pi / 2, 4.5, 2.0]]), np.ones(1, bool),
                     np.array([1]), np.array([0]), [7], gt[None], np.ones((1, 80), bool), modes[None],
                     np.array([[0.4, 0.2, 0.15, 0.1, 0.1, 0.05]]))


def test_panel_is_in_the_target_frame_with_labels():
    view = _line_view()
    ade, fde = target_errors(view)
    assert ade[0] == pytest.approx(0.0) and fde[0] == pytest.approx(0.0)
    # heading north: the ground truth runs along +x of the target frame, the road edge 2 m to its right (y = -2)
    assert to_frame(view.gt_future[0, -1:], view.target_pose(0))[0] == pytest.approx([16.0, 0.0])
    fig = scene_figure([(view, 0)])
    ax = fig.axes[0]
    gt_line = max(ax.lines, key=lambda ln: ln.get_zorder())  # drawn on top of everything
    assert gt_line.get_linestyle() != "-" and np.allclose(gt_line.get_xydata()[-1], [16.0, 0.0])
    # the map is drawn as one LineCollection per group
    edge = [seg for c in ax.collections if isinstance(c, LineCollection) for seg in c.get_segments()
            if np.allclose(seg[:, 1], -2.0)]
    assert edge and "minADE 0.00 m" in ax.get_title() and "target 7 (vehicle)" in ax.get_title()
    labels = sorted(t.get_text() for t in ax.texts)
    assert labels == ["1: 0.40", "2: 0.20", "3: 0.15", "4: 0.10", "5: 0.10", "6: 0.05"]
    widths = {round(ln.get_linewidth(), 3) for ln in ax.lines if ln.get_zorder() >= 5 and ln is not gt_line}
    assert len(widths) >= 4  # width grows with probability
    assert ax.get_xlabel().startswith("x along") and fig.legends and "ground truth" in [
        t.get_text() for t in fig.legends[0].get_texts()]


def test_labels_do_not_overlap():
    view = _line_view()
    view.modes[0] = view.modes[0, :1]  # every mode ends at the same point
    fig = scene_figure([(view, 0)])
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    # the label texts (their leader lines are a separate collection)
    boxes = [Text.get_window_extent(t, canvas.get_renderer()) for t in fig.axes[0].texts]
    assert len(boxes) == 6
    assert not any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1:])
    # every label moved off the shared endpoint (all but the first placed) has a leader line from it to the label
    end = to_frame(view.modes[0, 0, -1:], view.target_pose(0))[0]
    leaders = [seg for c in fig.axes[0].collections if isinstance(c, LineCollection) for seg in c.get_segments()
               if len(seg) == 2 and np.allclose(seg[0], end)]
    label_at = [np.asarray(t.get_position()) for t in fig.axes[0].texts]
    assert len(leaders) == 5
    assert all(sum(np.allclose(seg[1], p) for p in label_at) == 1 for seg in leaders)


def test_from_scenario_sample(womd_sample_file):
    (_, scenario), = iter_scenarios(womd_sample_file, split="val")
    ids = [scenario.tracks[r.track_index].id for r in scenario.tracks_to_predict]
    view = from_scenario(scenario, ids)
    assert view.num_targets == len(ids) and view.modes is None and len(view.map_polylines) == len(view.map_types)
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    ax = Figure().subplots()
    groups = draw_target(ax, view, 0)
    assert "road_edge" in groups and "no predictions" in ax.get_title()
