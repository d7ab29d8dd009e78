"""metrics/score.md: the score summary in words and tables, sanity rows beside every method."""

from __future__ import annotations

from collections.abc import Iterable

from pipeline.evaluation.methods import MethodName
from pipeline.evaluation.tables import FAMILIES, ReportTables
from pipeline.learning.rig import Z as RIG_Z
from pipeline.records import MethodKind, MethodResult, ScoreSummary, TrajectoryFigures

_FAMILY_LABEL = {str(causality): label for causality, label in FAMILIES}  # "yes" -> "causal end to end"


def _ci(value: float, lo: float, hi: float, digits: int = 2) -> str:
    return f"{value:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _pos(f: TrajectoryFigures) -> str:
    return _ci(f.position_rmse_m, f.position_rmse_ci95_lo_m, f.position_rmse_ci95_hi_m)


def _gospa(f: TrajectoryFigures) -> str:
    return _ci(f.gospa_m, f.gospa_ci95_lo_m, f.gospa_ci95_hi_m)


def _wrong(f: TrajectoryFigures) -> str:
    return f"{f.wrong_object_s:.1f} s ({100 * f.wrong_object_share:.1f} %)"


def _vel(f: TrajectoryFigures) -> str:
    return _ci(f.velocity_rmse_mps, f.velocity_rmse_ci95_lo_mps, f.velocity_rmse_ci95_hi_mps)


def _opt(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _all_frames(f: TrajectoryFigures) -> str:
    if f.position_rmse_all_frames_m is None:
        return "-"
    return _ci(f.position_rmse_all_frames_m, f.position_rmse_all_frames_ci95_lo_m or float("nan"),
               f.position_rmse_all_frames_ci95_hi_m or float("nan"))


def _label(name: str, r: MethodResult) -> str:
    """A method's name in a table; an oracle row says that it reads the truth."""
    return f"{name} (oracle: reads the truth)" if r.kind == MethodKind.oracle else name


def _method_row(name: str, r: MethodResult) -> str:
    """A row of the method tables: the name as score.json has it (its kind column marks an oracle)."""
    return (f"| {name} | {r.kind} | {r.causality} | {_pos(r)} | {_gospa(r)} | {_wrong(r)} | "
            f"{r.position_median_m:.2f} | "
            f"{r.position_p90_m:.2f} | {100 * r.track_loss_share:.1f} % | {_vel(r)} | {r.velocity_source} | "
            f"{_all_frames(r)} | {_opt(r.time_to_lock_s, 1)} |")


def _listing(names: list[str]) -> str:
    return ", ".join(f"`{n}`" for n in names) if names else "none"


def _grouped(names: list[str], universe: Iterable[str]) -> str:
    """`names` listed, an estimator all of whose methods in `universe` are among them as
    `<estimator>:*` with its forms named (so the verdict stays a few lines however many forms a
    variant has, and still names every method)."""
    def estimator(name: str) -> str:
        return str(MethodName.parse(name).estimator)

    chosen, pool = set(names), list(universe)
    parts: list[str] = []
    for est in dict.fromkeys(estimator(n) for n in names):
        forms = [n for n in pool if estimator(n) == est]
        if len(forms) > 1 and all(f in chosen for f in forms):
            named = ", ".join(str(MethodName.parse(f).form) for f in forms)
            parts.append(f"`{est}:*` (all {len(forms)} forms: {named})")
        else:
            parts += [f"`{n}`" for n in names if estimator(n) == est]
    return ", ".join(parts) if parts else "none"


def _verdict(summary: ScoreSummary, tables: ReportTables) -> list[str]:
    """At most a dozen lines: the best sanity row, what beats it and what does not (grouped by
    estimator), the best of each causal label against its own sanity row, the oracle, the networks
    against their anchors. Every row is in the tables below."""
    m, v = summary.methods, summary.verdict
    bp, bv = m[v.best_sanity_position], m[v.best_sanity_velocity]
    learned = [n for n, r in m.items() if r.kind == MethodKind.learned]
    baseline = [n for n, r in m.items() if r.kind == MethodKind.baseline]
    lines = [
        f"- Best sanity row on position: `{v.best_sanity_position}`, {_pos(bp)} m; on velocity: "
        f"`{v.best_sanity_velocity}`, {_vel(bv)} m/s.",
        f"- Beat it (whole interval below) on position: {_listing(v.beat_sanity_position)}; on velocity: "
        f"{_listing(v.beat_sanity_velocity)}.",
    ]
    lost_pos = [n for n in learned if n in v.not_beating_sanity_position]
    worse_pos = [n for n in learned if m[n].position_rmse_m >= bp.position_rmse_m]
    if lost_pos:
        lead = ("**No learned method beats it on position**" if len(lost_pos) == len(learned)
                else f"Learned methods that do **not** beat it on position ({len(lost_pos)} of {len(learned)})")
        lines.append(f"- {lead}: {_grouped(lost_pos, m)}; {len(worse_pos)} of them not even nominally below "
                     f"{bp.position_rmse_m:.2f} m.")
    lost_vel = [n for n in learned if n in v.not_beating_sanity_velocity]
    lost_base = [n for n in baseline if n in v.not_beating_sanity_position]
    lines.append(f"- Not beating it on velocity: {len(lost_vel)} of {len(learned)} learned methods; on position, "
                 f"baselines: {_grouped(lost_base, m)}.")
    check = tables.baseline_check
    if check.best is None:
        lines.append("- **The classical baseline does not beat the constant predictor: it is broken, not beaten.**")
    else:
        lines.append(f"- The classical (Kalman) baseline beats the constant predictor: best `{check.best}`, "
                     f"{_pos(m[check.best])} m vs {_pos(m[check.constant])} m.")
    best = {(label, kind): chosen for label, kind, chosen in tables.best_by_family}
    for label, family in v.by_causality.items():
        row = m[family.best_sanity_position]
        found = [f"best {kind} `{chosen}` {_pos(m[chosen])} m" for (lab, kind), chosen in best.items()
                 if lab == _FAMILY_LABEL[label]]
        lines.append(f"- Causal `{label}`: best sanity row `{family.best_sanity_position}`, {_pos(row)} m; beat it "
                     f"on position: {_listing(family.beat_sanity_position)}; " + "; ".join(found) + ".")
    if tables.oracle:
        lines.append("- The oracle association (reads the truth: only the candidates within 1 m of it; never best, "
                     "never judged): " + "; ".join(f"`{n}` {_pos(m[n])} m" for n in tables.oracle)
                     + ". Between it and a method lies association; between it and zero, sensing.")
    beating = [n for n, a in v.against_anchor.items() if a.beats_position]
    losing = [n for n, a in v.against_anchor.items() if not a.beats_position]
    median = [n for n, a in v.against_anchor.items() if a.lower_median]
    forms = list(v.against_anchor)
    lines.append(f"- Each per-frame network against its own anchor (same modalities, same form; `:*` its forms "
                 f"with an anchor): beats it on position: {_listing(beating)}. Does **not**: "
                 f"{_grouped(losing, forms)}. Lower median: {_grouped(median, forms)}.")
    return lines


def _table(summary: ScoreSummary, names: list[str]) -> list[str]:
    head = ["| method | kind | causal | position RMSE m [95 % CI] | GOSPA m [95 % CI] | wrong object | median m | "
            "p90 m | error > loss | velocity RMSE m/s [95 % CI] | velocity from | all frames m [95 % CI] | lock s |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    return head + [_method_row(n, summary.methods[n]) for n in names if n in summary.methods]


def _whole_flights(summary: ScoreSummary, names: list[str]) -> list[str]:
    """Against the world's exact truth on every frame (acquisition included), beside the recorded truth."""
    m = summary.methods
    if not names or m[names[0]].position_rmse_all_frames_m is None:
        return ["No world truth (a real recording): every figure is against the recorded ground truth only."]
    lines = ["| method | causal | recorded truth m [95 % CI] | every frame m [95 % CI] | first 2 s m | "
             "time to lock s | flights not locked |", "|---|---|---|---|---|---|---|"]
    for n in names:
        r = m[n]
        lines.append(f"| {_label(n, r)} | {r.causality} | {_pos(r)} | {_all_frames(r)} | "
                     f"{_opt(r.position_rmse_first_s_m)} | {_opt(r.time_to_lock_s, 1)} | "
                     f"{r.flights_not_locked} of {len(summary.test_sequences)} |")
    return lines


def _gospa_words(summary: ScoreSummary) -> list[str]:
    g = summary.gospa
    return [f"GOSPA: order p = {g.order}, cut-off c = {g.cutoff_m:g} m, alpha = {g.alpha} (`score.gospa_cutoff_m`). "
            "Each method gives one position a frame and there is one truth, so a frame's GOSPA is its error cut at "
            "c (beyond c GOSPA counts a missed target and a false one, c^p / alpha each); pooled, the root mean "
            "square over the scored frames, with the RMSE's two-level interval. Unlike the RMSE, a few seconds on "
            "something else cannot outweigh the rest. Wrong object: the seconds whose error exceeds c (each scored "
            "frame counts its flight's frame period), and their share of the scored test time."]


def _pools(summary: ScoreSummary, tables: ReportTables) -> list[str]:
    """Each pool of params score.pools beside the whole pool, the paper's own figures beside them."""
    lines = []
    for pool, scored in summary.pools.items():
        lines += ["", f"## Pool `{pool}` beside the whole pool", "",
                  f"{len(scored.flights)} of the {len(summary.test_sequences)} test flights (`score.pools.{pool}`): "
                  + ", ".join(f"`{f}`" for f in scored.flights) + ". The paper tested on one V1 rooftop flight of an "
                  "M300 (ranges under ~30 m): its LiDAR-only Kalman 2.79 m, its fusion with outlier fix and smoothing "
                  "1.67 m (Table 2), shown beside the methods that stand for them. Each pool has its own two-level "
                  "interval.", "",
                  f"| method | causal | whole pool RMSE m [95 % CI] | `{pool}` RMSE m [95 % CI] | whole pool GOSPA m "
                  f"[95 % CI] | `{pool}` GOSPA m [95 % CI] | `{pool}` wrong object | the paper m |",
                  "|---|---|---|---|---|---|---|---|"]
        for n in tables.pooled:
            if n in summary.methods and n in scored.methods:
                r, p = summary.methods[n], scored.methods[n]
                lines.append(f"| {_label(n, r)} | {r.causality} | {_pos(r)} | {_pos(p)} | {_gospa(r)} | {_gospa(p)} | "
                             f"{_wrong(p)} | {_opt(tables.paper_rmse_m.get(n))} |")
    return lines


_READINGS = {"by_interval": "holds, by interval", "nominal": "holds nominally only (the intervals overlap)",
             "reversed": "does not hold (reversed nominally; the intervals overlap)",
             "reversed_by_interval": "does not hold: reversed by interval"}


def _paper_form(summary: ScoreSummary, tables: ReportTables) -> list[str]:
    """Tables 2 and 3 as the paper prints them, its figures beside ours in the whole pool and in each
    pool, then a sentence per ordering the paper reports: whether it holds here."""
    pools = list(summary.pools)
    lines = []
    for table in tables.paper_form:
        lines += ["", f"### {table.title}", "",
                  "| the paper's row | method here | the paper: position m; velocity m/s | whole pool: position m "
                  "[95 % CI]; velocity m/s | " + " | ".join(f"`{p}`: position m [95 % CI]" for p in pools) + " |",
                  "|---|---|---|---|" + "---|" * len(pools)]
        for row in table.rows:
            r = summary.methods[row.method]
            cells = [_pos(summary.pools[p].methods[row.method]) if row.method in summary.pools[p].methods else "-"
                     for p in pools]
            lines.append(f"| {row.label} | `{row.method}` | {row.paper_position_m:.2f}; {row.paper_velocity_mps:.2f} "
                         f"| {_pos(r)}; {r.velocity_rmse_mps:.2f} | " + " | ".join(cells) + " |")
        lines.append("")
        by_pair: dict[tuple[str, str], list[str]] = {}
        for c in table.claims:
            by_pair.setdefault((c.lower, c.higher), []).append(
                f"{c.pool}: {_READINGS[c.reading]} ({c.lower_m:.2f} vs {c.higher_m:.2f} m)")
        paper_m = {row.method: row.paper_position_m for row in table.rows}
        for (lower, higher), readings in by_pair.items():
            lines.append(f"- The paper's `{lower}` below `{higher}` ({paper_m[lower]:.2f} vs {paper_m[higher]:.2f} m): "
                         + "; ".join(readings) + ".")
        if table.paper_order and table.order_here:
            order = ", ".join(f"`{m}`" for m in table.paper_order)
            here = "; ".join(f"{pool}: " + ("the same" if o == table.paper_order else ", ".join(f"`{m}`" for m in o))
                             for pool, o in table.order_here.items())
            lines.append(f"- The paper's post-processing rows by position RMSE, lowest first: {order}. Here, {here}.")
    return lines


def render_score_markdown(summary: ScoreSummary, tables: ReportTables) -> str:
    """metrics/score.md of `summary`; which rows each table holds is `tables`' choice."""
    cov = summary.coverage
    boot = summary.bootstrap
    seqs = summary.test_sequences
    lines = [
        f"# Trajectory scores on {len(seqs)} held-out flights (split `{summary.split}`)", "",
        f"Flights: {', '.join(f'`{s}`' for s in seqs)}. {cov.samples} frames, {cov.with_ground_truth} with ground "
        f"truth (interpolated to the LiDAR stamp), {cov.with_truth_velocity} with a truth velocity; "
        f"{cov.with_lidar_points} with LiDAR points, {cov.with_radar_points} with radar points, "
        f"{cov.with_no_points} with none.",
        "",
        f"Every pooled RMSE has a 95 % two-level bootstrap interval (the flights drawn with replacement, then "
        f"circular blocks of {boot['block_s']:g} s within each; {int(boot['replicates'])} replicates, seed "
        f"{int(boot['seed'])}; a flight's own interval: its blocks); one method beats another only "
        "when its whole interval lies below the other's. Seeds: "
        + ", ".join(f"{k} {v}" for k, v in summary.seeds.items())
        + ". Velocities are each method's own estimate where it has one (`state`), else differences of its "
        "track (central offline, backward causal); see docs/EVALUATION.md. causal `yes`: neither the method "
        "nor its inputs use a future frame; `estimator`: the method uses no future frame of the shards, but "
        "reads the kept Mid-360 clusters, whose background map and LSTM filter look ahead (the whole flight, "
        "2 s blocks); `no`: offline, may use the whole flight.",
        "", "## Verdict", "", *_verdict(summary, tables), "",
        "## Whole flights: every frame against the world's exact truth", "",
        "The recorded ground truth starts late, ends early and has a gap; on synthetic recordings the world's "
        "truth covers every frame (acquisition included). Locked: the error stays below 1 m for 2 s "
        "(`score.lock_m`, `score.lock_hold_s`); the time is the mean over the flights that lock.", "",
        *_whole_flights(summary, tables.whole_flight), "",
        "## Every method, pooled over the test flights", "",
        *_table(summary, tables.every_method), "",
        "(error > loss: share of frames with a position error above the track-loss threshold.)", "",
        *_gospa_words(summary), "",
        "## Per flight (position RMSE m [95 % CI]; velocity RMSE m/s; seconds on a wrong object)", "",
        "| method | " + " | ".join(seqs) + " |", "|---|" + "---|" * len(seqs),
    ]
    for name in tables.per_flight:
        if name in summary.per_sequence:
            flights = summary.per_sequence[name]
            cells = [f"{_pos(flights[s])}; {flights[s].velocity_rmse_mps:.2f}; {flights[s].wrong_object_s:.1f} s"
                     for s in seqs]
            lines.append(f"| {_label(name, summary.methods[name])} | " + " | ".join(cells) + " |")
    lines += ["", "## The paper's tables, in form", "",
              "Table 2 (baseline vs fusion) and Table 3 (loss and post-processing), same rows as the paper, "
              "measured here:", "",
              *_table(summary, tables.paper), "",
              "Cross-attention (paper form: one key, softmax = 1; token form over the other modality's points) and "
              "modalities (each network sees only its own points, anchor included):", "",
              *_table(summary, tables.ablations), *_paper_form(summary, tables), *_pools(summary, tables)]
    if tables.training_seeds:
        lines += ["", "## Training seeds", "", "The same variant trained with another seed (`<variant>_seed<k>`): "
                  "how much training alone moves a figure.", "", *_table(summary, tables.training_seeds)]
    if summary.classification is not None:
        lines += ["", *_classification(summary)]
    return "\n".join(lines) + "\n"


def _classification(summary: ScoreSummary) -> list[str]:
    c = summary.classification
    assert c is not None
    lo, hi = c.flight_accuracy_ci95
    f_lo, f_hi = c.frame_accuracy_ci95
    above = f_lo > max(c.chance_accuracy, c.majority_frame_share)
    flights_above = lo > max(c.chance_accuracy, c.majority_flight_share)
    committed = (f"; {len(c.test_flights) - c.unknown_flights} given a type, {c.committed_accuracy:.2f} of them right"
                 if c.committed_accuracy is not None else "")
    seen_in_training = (f" {c.named_as_training} of them carry a training flight's name: on the classifier's own "
                        "shards they are not held out; on another draw of the world (`scripts/replicate.sh`) they are "
                        "new recordings." if c.named_as_training else "")
    lines = ["## Drone-type classification (" + ("held-out flights, " if not c.named_as_training else "")
             + "every type on both sides)", "",
             f"Trained on {', '.join(f'`{f}`' for f in c.train_flights)}; tested on {len(c.test_flights)} "
             f"flights.{seen_in_training} Flight accuracy {c.flight_accuracy:.2f} [{lo:.2f}, {hi:.2f}] (Wilson; an "
             f"unknown flight counts as wrong), the most common test type's share of flights "
             f"{c.majority_flight_share:.2f}"
             + (" (the interval lies above it and chance)" if flights_above else
                " (**the interval is not above it and chance**)")
             + f"; {c.unknown_flights} {'flight' if c.unknown_flights == 1 else 'flights'} unknown (unlike every "
             f"type's training flights, or {len(c.other_rig)} of them with another rig's beam spacing){committed}. "
             f"Frame "
             f"accuracy {c.frame_accuracy:.2f} [{f_lo:.2f}, {f_hi:.2f}] over {c.frames} frames; chance "
             f"{c.chance_accuracy:.2f}, the most common test type's share of frames {c.majority_frame_share:.2f}. "
             + ("The frame accuracy's interval lies above both." if above else
                "**The frame accuracy is not above both chance levels.**"), ""]
    if c.flights_lidar_saw < len(c.test_flights) and c.accuracy_where_lidar_saw_ci95 is not None:
        s_lo, s_hi = c.accuracy_where_lidar_saw_ci95
        lines += [f"On {len(c.test_flights) - c.flights_lidar_saw} of the test flights no LiDAR point came within "
                  f"1.5 m of the drone in any frame (from the truth, a diagnostic): nothing showed its shape. On the "
                  f"{c.flights_lidar_saw} others the flight accuracy is {c.accuracy_where_lidar_saw:.2f} "
                  f"[{s_lo:.2f}, {s_hi:.2f}].", ""]
    held = c.heldout_calibration
    threshold = (f"unknown beyond novelty {held.novelty_threshold:.2f}, the largest of {held.novelty_flights} "
                 "held-out flights' distances" if held and held.novelty_threshold is not None
                 else "no flight could be measured for novelty")
    if held and held.rig_spacing_rad is not None:
        threshold += (f"; the training rig's Mid-360 beam spacing {held.rig_spacing_rad * 1e3:.1f} mrad over "
                      f"{held.rig_flights} flights, another rig's beyond {RIG_Z:g} standard errors")
    lines += [f"Calibration: the flights' confidence has an expected calibration error of {c.flight_ece:.2f} here"
              + (f"; on the {held.flights} training flights, each held out, {held.flight_ece:.2f} "
                 f"({held.flight_ece_untempered:.2f} untempered; frames {held.frame_ece:.2f}, "
                 f"{held.frame_ece_untempered:.2f} untempered; temperatures {held.frame_temperature:.3g} for frames, "
                 f"{held.flight_temperature:.3g} for flights; held-out flight accuracy {held.flight_accuracy:.2f}; "
                 f"{threshold})" if held else "") + ".", "",
              "| flight | type | predicted | confidence | novelty | beam spacing / training rig's "
              "| frames the LiDAR saw it |", "|---|---|---|---|---|---|---|"]

    def ratio(f: str) -> str:
        r = c.beam_spacing_ratio.get(f)
        return "-" if r is None else f"{r:.2f}" + (" (another rig)" if f in c.other_rig else "")

    lines += [f"| {f} | {t} | {c.predicted[f]} | {c.confidence[f]:.2f} | {c.novelty[f]:.2f} | {ratio(f)} | "
              f"{c.frames_lidar_saw[f]} |" for f, t in c.test_flights.items()]
    for what, confusion, columns in (("Flights", c.confusion_flights, [*c.classes, "unknown"]),
                                     ("Frames", c.confusion_frames, c.classes)):
        lines += ["", f"{what} (rows: true type, columns: predicted):", "",
                  "| | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
        lines += [f"| {name} | " + " | ".join(str(v) for v in row) + " |"
                  for name, row in zip(c.classes, confusion, strict=True)]
    return lines
