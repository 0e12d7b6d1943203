"""Metric report: official breakdown names, -1 for absent breakdowns, averages over those that exist, table."""

from __future__ import annotations

from flows.metrics import config as C

METRIC_NAMES = ("minADE", "minFDE", "MissRate", "OverlapRate", "mAP", "soft_mAP")
# The official op's outputs (it has no soft mAP).
OP_METRIC_NAMES = ("minADE", "minFDE", "MissRate", "OverlapRate", "mAP")


def _mean(entries: list[dict]) -> dict:
    return {m: sum(e[m] for e in entries) / len(entries) for m in METRIC_NAMES}


def build_report(values: dict[tuple[int, int], dict]) -> dict:
    """Report dict from per-(type index, step index) entries of the breakdowns that exist.

    `breakdowns` lists only existing breakdowns (as the official case JSONs do); `op_breakdowns`
    has all 9 with -1 for the absent ones (as the official op writes them); the averages are
    unweighted means over the existing breakdowns.
    """
    breakdowns = {C.breakdown_name(t, s): v for (t, s), v in sorted(values.items())}
    op_breakdowns = {}
    for t in range(len(C.OBJECT_TYPE_CODES)):
        for s in range(len(C.MEASUREMENT_STEPS)):
            entry = values.get((t, s))
            op_breakdowns[C.breakdown_name(t, s)] = {
                m: (entry[m] if entry is not None else -1.0) for m in OP_METRIC_NAMES
            }
    by_type = {}
    for t, name in enumerate(C.OBJECT_TYPE_NAMES):
        entries = [v for (ti, _), v in sorted(values.items()) if ti == t]
        if entries:
            by_type[f"TYPE_{name}"] = _mean(entries)
    by_horizon = {}
    for s, name in enumerate(C.HORIZON_NAMES):
        entries = [v for (_, si), v in sorted(values.items()) if si == s]
        if entries:
            by_horizon[name] = _mean(entries)
    average = _mean(list(values.values())) if values else {m: 0.0 for m in METRIC_NAMES}
    return {
        "breakdowns": breakdowns,
        "op_breakdowns": op_breakdowns,
        "by_object_type": by_type,
        "by_horizon": by_horizon,
        "average": average,
    }


def format_table(report: dict) -> str:
    """A fixed-width text table of every breakdown, the per-type and per-horizon means and the average."""
    header = f"{'breakdown':<20}" + "".join(f"{m:>12}" for m in METRIC_NAMES) + f"{'agents':>8}"
    lines = [header, "-" * len(header)]
    for name, v in report["breakdowns"].items():
        lines.append(f"{name:<20}" + "".join(f"{v[m]:>12.4f}" for m in METRIC_NAMES) + f"{v['counts']['agents']:>8d}")
    for group in ("by_object_type", "by_horizon"):
        for name, v in report[group].items():
            lines.append(f"{name:<20}" + "".join(f"{v[m]:>12.4f}" for m in METRIC_NAMES))
    lines.append(f"{'average':<20}" + "".join(f"{report['average'][m]:>12.4f}" for m in METRIC_NAMES))
    return "\n".join(lines)


def flat_metrics(report: dict, prefix: str = "val") -> dict[str, float]:
    """Flat logger names: `val/mAP` (average), `val/VEHICLE_8s/mAP`, `val/VEHICLE/mAP`, `val/8s/mAP`."""
    out = {f"{prefix}/{m}": float(report["average"][m]) for m in METRIC_NAMES}
    for t, type_name in enumerate(C.OBJECT_TYPE_NAMES):
        for s, horizon in enumerate(C.HORIZON_NAMES):
            entry = report["breakdowns"].get(C.breakdown_name(t, s))
            if entry is not None:
                out.update({f"{prefix}/{type_name}_{horizon}/{m}": float(entry[m]) for m in METRIC_NAMES})
        entry = report["by_object_type"].get(f"TYPE_{type_name}")
        if entry is not None:
            out.update({f"{prefix}/{type_name}/{m}": float(entry[m]) for m in METRIC_NAMES})
    for horizon, entry in report["by_horizon"].items():
        out.update({f"{prefix}/{horizon}/{m}": float(entry[m]) for m in METRIC_NAMES})
    return out
