"""``python -m selective_jax.models``: every registered model and its trainable parameters."""

import sys

from selective_jax.models.registry import MODELS


def format_table() -> str:
    rows = [("model", "network", "parameters", "official checkpoint", "paper")]
    for spec in MODELS.values():
        rows.append((spec.name, spec.title, f"{spec.count_parameters():,}", "yes" if spec.released else "-", spec.paper))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(cell.rjust(w) if i == 2 else cell.ljust(w) for i, (cell, w) in enumerate(zip(row, widths)))
             for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines.append("IGEV models count 16 parameters fewer than the official code: a BatchNorm3d that the "
                 "official hourglass builds and never applies.")
    lines.append("DLNR models count 828,196 fewer: the extractor's refinement stage and output conv, which "
                 "DLNR's forward never calls.")
    return "\n".join(lines)


if __name__ == "__main__":
    print(format_table())
    sys.exit(0)
