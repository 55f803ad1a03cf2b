"""Plotly figures of one input's membership functions, drawn from the engine's own MF code."""

from __future__ import annotations

import numpy as np
import plotly.graph_objects as go

from clinic_ui.rule_table import label
from core_fuzzy.variables import InputVariable

#: Calm, distinguishable colours (colour-blind safe, Okabe-Ito).
COLORS = ("#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#D55E00", "#F0E442")
POINTS = 241


def memberships(var: InputVariable, highlight: str | None = None) -> go.Figure:
    """Every term of ``var`` over its range; ``highlight`` drawn thicker."""
    xs = np.linspace(var.range[0], var.range[1], POINTS)
    fig = go.Figure()
    for i, term in enumerate(var.terms):
        wide = term.name == highlight
        fig.add_trace(go.Scatter(
            x=xs, y=term.mf(xs), mode="lines", name=label(term.name),
            line={"color": COLORS[i % len(COLORS)], "width": 3.5 if wide else 2}))
    fig.update_layout(
        margin={"l": 40, "r": 10, "t": 30, "b": 36},
        paper_bgcolor="rgba(0,0,0,0)", plot_bgcolor="#fafbfc",
        legend={"orientation": "h", "y": 1.18, "x": 0, "font": {"size": 11}},
        xaxis={"title": {"text": var.name, "font": {"size": 11}}, "range": list(var.range),
               "gridcolor": "#e4e7eb"},
        yaxis={"title": {"text": "μ", "font": {"size": 11}}, "range": [-0.02, 1.05],
               "gridcolor": "#e4e7eb"})
    return fig
