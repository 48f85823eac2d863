"""LaTeX escaping for the ``.tex`` tables (leaderboard, ablation reports): one function, so every table escapes the
same characters the same way."""

from __future__ import annotations

_ESCAPES = {
    "\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "_": r"\_", "#": r"\#", "$": r"\$", "{": r"\{", "}": r"\}",
    "±": r"$\pm$",
}
_TABLE = str.maketrans(_ESCAPES)


def tex_escape(text: str) -> str:
    """``text`` with LaTeX's special characters escaped, in one pass: what an escape inserts (the braces of
    ``\\textbackslash{}``, the dollars of ``$\\pm$``) is never escaped again."""
    return text.translate(_TABLE)
