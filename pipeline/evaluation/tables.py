"""Which methods each part of score's tables (metrics/score.md) shows. `stages/render/score_markdown.py`
renders them; the choice of rows, and the comparisons its sentences state, are made here from the scores."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from pipeline.config import ScoreParams
from pipeline.evaluation.methods import Estimator, Form, MethodName, VariantName
from pipeline.evaluation.scoring import beats, best
from pipeline.records import Causality, MethodKind, PoolScores, ScoreSummary, TrajectoryFigures

ORDER = {MethodKind.sanity: 0, MethodKind.baseline: 1, MethodKind.learned: 2, MethodKind.oracle: 3}
# the report's "best of" lines: each causal family, classical then learned
FAMILIES = ((Causality.yes, "causal end to end"), (Causality.estimator, "causal estimator"),
            (Causality.no, "offline"))
# the paper's position RMSE (its Table 2), on one V1 rooftop M300 test flight: the anchors of the
# paper's-conditions pool (`score.pools`)
PAPER_KALMAN_RMSE_M = 2.79  # the LiDAR-only Kalman filter
PAPER_FUSION_POST_RMSE_M = 1.67  # the fusion network with outlier fix and smoothing


@dataclass(frozen=True)
class PaperRow:
    """One row of the paper's Table 2 or 3: its label, its figures, the method that stands for it here."""

    label: str
    method: str
    paper_position_m: float
    paper_velocity_mps: float


@dataclass(frozen=True)
class PaperClaim:
    """An ordering the paper's table shows, `lower` below `higher` on position RMSE, as it reads
    here in one pool: `by_interval` (the whole interval below), `nominal` (the figure below, the
    intervals overlap), `reversed` (the figure above, intervals overlap), `reversed_by_interval`."""

    lower: str
    higher: str
    pool: str  # "whole pool" or a pool of params score.pools
    reading: str
    lower_m: float
    higher_m: float


@dataclass(frozen=True)
class PaperTable:
    title: str
    rows: list[PaperRow]
    claims: list[PaperClaim]
    # the paper's post-processing rows by position RMSE, lowest first, beside the same rows here per pool
    paper_order: list[str] | None = None
    order_here: dict[str, list[str]] | None = None


@dataclass(frozen=True)
class BaselineCheck:
    """Whether the classical (Kalman) baseline beats the constant predictor: a baseline that does
    not is broken, not beaten (docs/EVALUATION.md)."""

    constant: str
    beating: list[str]  # the baseline's forms whose interval lies wholly below the constant's
    best: str | None  # the best of them


@dataclass(frozen=True)
class ReportTables:
    every_method: list[str]  # sanity rows, then baselines, learned methods and the oracle rows, by name
    oracle: list[str]  # the oracle rows (they read the truth): beside the methods in each trajectory table
    per_flight: list[str]  # sanity and paper rows, the best of each family (a few flights decide a pool), the oracle
    paper: list[str]  # Table 2 and Table 3 of the paper, in form
    ablations: list[str]  # attention form and modalities
    baseline_check: BaselineCheck
    best_by_family: list[tuple[str, MethodKind, str]]  # (family label, kind, method)
    whole_flight: list[str]  # the best sanity row of each label and the best of each family
    training_seeds: list[str]  # a variant and its reruns with other seeds (`<variant>_seed<k>`), form by form
    pooled: list[str]  # the rows of each pool's table (`score.pools`): the paper's, the best, the oracle
    paper_rmse_m: dict[str, float]  # the paper's own figure of the methods that stand for its rows
    paper_form: list[PaperTable]  # Tables 2 and 3 in the paper's form, whole pool and each pool, orderings checked


def _name(estimator: Estimator | str, form: Form | None = None) -> str:
    """A method's name as the scores hold it (a `str` estimator: a trained variant)."""
    return str(MethodName(estimator if isinstance(estimator, Estimator) else VariantName(estimator), form))


def report_tables(summary: ScoreSummary, params: ScoreParams) -> ReportTables:
    m, main = summary.methods, summary.main
    both = Form.outlier_fix_and_smoothing
    constant = _name(Estimator.constant)
    kalman_filter, kalman_rts = _name(Estimator.kalman, Form.tracker), _name(Estimator.kalman, Form.smoother)
    paper = [kalman_filter, kalman_rts, _name(Estimator.kalman, both), _name(main, both),
             _name(params.loss_ablation, Form.none), _name(main, Form.none), _name(main, Form.smoothing),
             _name(main, Form.outlier_fix)]
    baseline = [n for n, r in m.items() if r.kind == MethodKind.baseline]
    kalman = [n for n in baseline if MethodName.parse(n).estimator == Estimator.kalman] or baseline
    beating = [n for n in kalman if beats(m[n], m[constant])]
    best_beating = min(beating, key=lambda n: m[n].position_rmse_m) if beating else None
    kinds = (MethodKind.baseline, MethodKind.learned)
    families = [(label, kind, chosen) for family, label in FAMILIES for kind in kinds
                if (chosen := best(m, kind, family)) is not None]
    oracle = sorted(n for n, r in m.items() if r.kind == MethodKind.oracle)
    return ReportTables(
        every_method=sorted(m, key=lambda n: (ORDER[m[n].kind], n)),
        oracle=oracle,
        per_flight=list(dict.fromkeys([summary.verdict.best_sanity_position, constant, kalman_filter, kalman_rts,
                                       _name(main, Form.causal), _name(main, both), *(c for _, _, c in families),
                                       *oracle])),
        paper=paper,
        ablations=[_name(v, form) for v in params.ablations for form in (Form.causal, both)],
        baseline_check=BaselineCheck(constant, beating, best_beating),
        best_by_family=families,
        whole_flight=list(dict.fromkeys([*(f.best_sanity_position for f in summary.verdict.by_causality.values()),
                                         kalman_filter, kalman_rts, *(c for _, _, c in families), *oracle])),
        training_seeds=_seed_rows(m),
        pooled=list(dict.fromkeys([summary.verdict.best_sanity_position, *paper, *(c for _, _, c in families),
                                   *oracle])),
        paper_rmse_m={kalman_filter: PAPER_KALMAN_RMSE_M, _name(main, both): PAPER_FUSION_POST_RMSE_M},
        paper_form=paper_tables(summary.methods, summary.pools, summary.main, params.loss_ablation))


def _reading(lower: TrajectoryFigures, higher: TrajectoryFigures) -> str:
    if beats(lower, higher):
        return "by_interval"
    if beats(higher, lower):
        return "reversed_by_interval"
    return "nominal" if lower.position_rmse_m < higher.position_rmse_m else "reversed"


def paper_tables(methods: Mapping[str, TrajectoryFigures], pools: Mapping[str, PoolScores], main: str,
                 loss_ablation: str) -> list[PaperTable]:
    """The paper's Table 2 (its LiDAR-only Kalman baseline against its fusion with outlier fix and
    smoothing) and Table 3 (RMSE loss against Smooth L1, then the post-processing), each row beside
    the method that stands for it, and each ordering the paper reports checked in the whole pool and
    in every pool of params score.pools. Rows whose method was not scored are left out."""
    both = Form.outlier_fix_and_smoothing
    figures_by_pool: dict[str, Mapping[str, TrajectoryFigures]] = {"whole pool": methods}
    figures_by_pool |= {name: scored.methods for name, scored in pools.items()}
    kalman, fused = _name(Estimator.kalman, Form.tracker), _name(main, both)
    table2 = [PaperRow("baseline (LiDAR-only Kalman)", kalman, PAPER_KALMAN_RMSE_M, 1.73),
              PaperRow("multi-modal bidirectional attention (outlier fix + smoothing)", fused,
                       PAPER_FUSION_POST_RMSE_M, 1.38)]
    post = {Form.none: ("Smooth L1 loss (no post-processing)", 1.78, 5.26),
            Form.smoothing: ("smoothing (window 5)", 1.75, 1.59),
            Form.outlier_fix: ("outlier fix (threshold 2 m)", 1.61, 3.13),
            both: ("outlier fix + smoothing", 1.67, 1.38)}
    table3 = [PaperRow("RMSE loss (no post-processing)", _name(loss_ablation, Form.none), 3.20, 7.36),
              *(PaperRow(label, _name(main, form), position, velocity) for form, (label, position, velocity)
                in post.items())]

    def claims(pairs: list[tuple[str, str]]) -> list[PaperClaim]:
        return [PaperClaim(lo, hi, pool, _reading(figures[lo], figures[hi]), figures[lo].position_rmse_m,
                           figures[hi].position_rmse_m)
                for lo, hi in pairs for pool, figures in figures_by_pool.items() if lo in figures and hi in figures]

    post_rows = [r for r in table3[1:] if r.method in methods]
    paper_order = [r.method for r in sorted(post_rows, key=lambda r: r.paper_position_m)]
    order_here = {pool: sorted((r.method for r in post_rows if r.method in figures),
                               key=lambda n: figures[n].position_rmse_m) for pool, figures in figures_by_pool.items()}
    return [PaperTable("Table 2: the baseline against the fusion", [r for r in table2 if r.method in methods],
                       claims([(fused, kalman)])),
            PaperTable("Table 3: the loss, then the post-processing", [r for r in table3 if r.method in methods],
                       claims([(_name(main, Form.none), table3[0].method)]), paper_order, order_here)]


def plotted_methods(summary: ScoreSummary) -> list[str]:
    """The per-flight plots' methods (PNG and HTML): the best sanity row, the paper's fusion, the
    best offline baseline, the best offline and the best causal-estimator learned methods."""
    fallback = summary.verdict.best_sanity_position
    families = ((MethodKind.baseline, Causality.no), (MethodKind.learned, Causality.no),
                (MethodKind.learned, Causality.estimator))
    shown = [fallback, _name(summary.main, Form.outlier_fix_and_smoothing),
             *(best(summary.methods, kind, family, fallback) for kind, family in families)]
    return [m for m in dict.fromkeys(shown) if m is not None and m in summary.methods]


def _seed_rows(methods: dict) -> list[str]:
    """`<variant>:<form>` beside `<variant>_seed<k>:<form>` for every variant trained again."""
    estimators = {str(MethodName.parse(n).estimator) for n in methods}
    reruns = sorted(e for e in estimators if "_seed" in e)
    rows = []
    for rerun in reruns:
        base = rerun.rsplit("_seed", 1)[0]
        for form in (Form.smoother, Form.tracker, Form.outlier_fix_and_smoothing, Form.causal):
            rows += [n for n in (_name(base, form), _name(rerun, form)) if n in methods]
    return list(dict.fromkeys(rows))
