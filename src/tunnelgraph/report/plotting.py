"""Matplotlib helpers shared by the report's figures: the Agg backend, PNG bytes, colours."""

from __future__ import annotations

import io
from typing import Any

COLORS = {"none": "tab:gray", "sequential": "tab:orange", "graph": "tab:blue"}


def plt_agg() -> Any:
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def png(fig: Any) -> bytes:
    """The figure as PNG bytes (110 dpi, tight), closed afterwards."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()
