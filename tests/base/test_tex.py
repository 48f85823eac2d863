"""The one LaTeX escape of every .tex table."""

from __future__ import annotations

import pytest

from niva.tex import tex_escape


@pytest.mark.parametrize("text, tex", [
    ("a_b & 5 % #1", r"a\_b \& 5 \% \#1"),
    ("$x$ {y}", r"\$x\$ \{y\}"),
    ("0.74 ± 0.01", r"0.74 $\pm$ 0.01"),
    ("plain text, 1.5M", "plain text, 1.5M"),
])
def test_special_characters_are_escaped(text, tex):
    assert tex_escape(text) == tex


def test_what_an_escape_inserts_is_not_escaped_again():
    # backslash first: its braces stay braces; the dollars of $\pm$ stay math delimiters
    assert tex_escape("a\\b") == r"a\textbackslash{}b"
    assert tex_escape("\\{±}") == r"\textbackslash{}\{$\pm$\}"
