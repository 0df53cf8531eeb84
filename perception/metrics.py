"""Binary-classification metrics for both networks (no scikit-learn needed): accuracy, precision, recall, F1,
average precision, confusion matrix, precision-recall curve."""

from __future__ import annotations

import numpy as np


def confusion(y_true: np.ndarray, y_pred: np.ndarray) -> dict[str, int]:
    t = np.asarray(y_true).astype(bool).ravel()
    p = np.asarray(y_pred).astype(bool).ravel()
    return {"tp": int(np.sum(t & p)), "fp": int(np.sum(~t & p)), "fn": int(np.sum(t & ~p)),
            "tn": int(np.sum(~t & ~p))}


def average_precision(y_true: np.ndarray, scores: np.ndarray) -> float | None:
    """Area under the precision-recall curve as the mean of the precision at each true positive (ranked by
    score, ties broken by order); None when there is no positive."""
    t = np.asarray(y_true).astype(bool).ravel()
    s = np.asarray(scores, dtype=float).ravel()
    if not t.any():
        return None
    order = np.argsort(-s, kind="stable")
    hits = t[order]
    precision_at = np.cumsum(hits) / np.arange(1, len(hits) + 1)
    return float(precision_at[hits].mean())


def pr_curve(y_true: np.ndarray, scores: np.ndarray, n: int = 101) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(thresholds, precision, recall) at ``n`` thresholds in [0, 1]."""
    t = np.asarray(y_true).astype(bool).ravel()
    s = np.asarray(scores, dtype=float).ravel()
    th = np.linspace(0, 1, n)
    prec, rec = [], []
    for x in th:
        p = s >= x
        tp = np.sum(p & t)
        prec.append(tp / p.sum() if p.sum() else 1.0)
        rec.append(tp / t.sum() if t.sum() else 0.0)
    return th, np.array(prec), np.array(rec)


def binary_metrics(y_true: np.ndarray, scores: np.ndarray, threshold: float = 0.5) -> dict:
    """accuracy, precision, recall, f1, average_precision, confusion, positive_fraction, n."""
    t = np.asarray(y_true).astype(bool).ravel()
    s = np.asarray(scores, dtype=float).ravel()
    c = confusion(t, s >= threshold)
    n = len(t)
    prec = c["tp"] / (c["tp"] + c["fp"]) if c["tp"] + c["fp"] else None
    rec = c["tp"] / (c["tp"] + c["fn"]) if c["tp"] + c["fn"] else None
    f1 = 2 * prec * rec / (prec + rec) if prec and rec else (0.0 if prec is not None and rec is not None else None)
    return {"n": n, "accuracy": (c["tp"] + c["tn"]) / n if n else None, "precision": prec, "recall": rec,
            "f1": f1, "average_precision": average_precision(t, s), "confusion": c,
            "positive_fraction": float(t.mean()) if n else None, "threshold": threshold}
