"""Grouped bar charts as plain SVG (the docs' figures; no plotting library needed)."""

from __future__ import annotations

from html import escape

PALETTE = ("#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860")


def grouped_bars_svg(groups: list[str], series: dict[str, list[float | None]], title: str, y_max: float = 1.0) -> str:
    """One group of bars per entry of ``groups``, one bar per series; values clipped to [0, y_max]."""
    names = list(series)
    bar = 16 if len(names) > 2 else 26
    group_width = bar * len(names) + 24
    left, bottom, plot_h = 50, 250, 200
    width = left + group_width * len(groups) + 20
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{max(width, 360)}" height="{300 + 16 * ((len(names) + 2) // 3)}" '
             f'font-family="sans-serif" font-size="11">', f'<text x="{left}" y="16" font-size="13">{escape(title)}</text>']
    for k in range(5):
        tick = y_max * k / 4
        y = bottom - plot_h * k / 4
        parts.append(f'<line x1="{left}" x2="{width}" y1="{y}" y2="{y}" stroke="#ddd"/><text x="6" y="{y + 4}">{tick:.2f}</text>')
    for g, group in enumerate(groups):
        x0 = left + 10 + g * group_width
        for j, name in enumerate(names):
            value = series[name][g]
            h = 0.0 if value is None else max(0.0, min(value, y_max)) / y_max * plot_h
            x = x0 + j * bar
            parts.append(f'<rect x="{x}" y="{bottom - h}" width="{bar - 3}" height="{h}" fill="{PALETTE[j % len(PALETTE)]}"/>')
            label = "n/a" if value is None else f"{value:.2f}"
            parts.append(f'<text x="{x}" y="{bottom - h - 3}" font-size="8">{label}</text>')
        parts.append(f'<text x="{x0}" y="{bottom + 14}" font-size="10">{escape(group)}</text>')
    for j, name in enumerate(names):
        x, y = left + 150 * (j % 3), bottom + 34 + 16 * (j // 3)
        parts.append(f'<rect x="{x}" y="{y - 9}" width="10" height="10" fill="{PALETTE[j % len(PALETTE)]}"/><text x="{x + 14}" y="{y}">{escape(name)}</text>')
    parts.append("</svg>")
    return "\n".join(parts)
