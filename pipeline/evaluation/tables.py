"""Which methods each part of score's tables (metrics/score.md) shows. `stages/render/score_markdown.py`
renders them; the choice of rows, and the comparisons its sentences state, are made here from the scores."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.config import ScoreParams
from pipeline.evaluation.methods import Estimator, Form, MethodName, VariantName
from pipeline.evaluation.scoring import beats, best
from pipeline.records import Causality, MethodKind, ScoreSummary

ORDER = {MethodKind.sanity: 0, MethodKind.baseline: 1, MethodKind.learned: 2, MethodKind.oracle: 3}
# the report's "best of" lines: each causal family, classical then learned
FAMILIES = ((Causality.yes, "causal end to end"), (Causality.estimator, "causal estimator"),
            (Causality.no, "offline"))
# the paper's position RMSE (its Table 2), on one V1 rooftop M300 test flight: the anchors of the
# paper's-conditions pool (`score.pools`)
PAPER_KALMAN_RMSE_M = 2.79  # the LiDAR-only Kalman filter
PAPER_FUSION_POST_RMSE_M = 1.67  # the fusion network with outlier fix and smoothing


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
        paper_rmse_m={kalman_filter: PAPER_KALMAN_RMSE_M, _name(main, both): PAPER_FUSION_POST_RMSE_M})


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
