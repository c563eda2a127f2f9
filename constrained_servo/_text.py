"""Help texts without reST markup: docstrings written for Sphinx, shown on a terminal.

Every command-line parser of the package (``constrained-servo`` and its studies) formats its
description, epilog and option help through :class:`PlainHelpMixin`, which applies
:func:`strip_roles`: ``:mod:`~a.b.c``` reads ``c``, ``:func:`a.b``` reads ``a.b``,
``:class:`text <target>``` reads ``text`` and ````literal```` reads ``literal``.
"""

from __future__ import annotations

import argparse
import re
import textwrap

#: A Sphinx role (``:func:``, ``:py:class:``, ...) with its backquoted target.
_ROLE = re.compile(r":(?:[A-Za-z]+:)?[A-Za-z]+:`(~?)([^`]*)`")
#: A role's explicit target (``text <target>``).
_TARGET = re.compile(r"^(.*?)\s*<[^<>]*>$", re.S)
#: Inline literals (``x``).
_LITERAL = re.compile(r"``([^`]+)``")


def _plain(text: str) -> str:
    def role(m: re.Match[str]) -> str:
        tilde, target = m.group(1), m.group(2).strip()
        named = _TARGET.match(target)
        if named and named.group(1):
            return named.group(1)
        return target.rsplit(".", 1)[-1] if tilde else target

    return _LITERAL.sub(r"\1", _ROLE.sub(role, text))


def strip_roles(text: str) -> str:
    """``text`` with its reST roles and inline literals as plain words (see the module).

    A prose paragraph (no indented line) that lost markup is refilled to the width of its
    longest line, so that a description kept as written does not come out ragged.
    """
    out = []
    for para in text.split("\n\n"):
        plain = _plain(para)
        lines = para.splitlines()
        if plain != para and lines and not any(ln[:1].isspace() for ln in lines):
            width = max(len(ln) for ln in lines)
            plain = textwrap.fill(" ".join(plain.split()), width)
        out.append(plain)
    return "\n\n".join(out)


class PlainHelpMixin(argparse.HelpFormatter):
    """A help formatter whose descriptions, epilogs and option help carry no reST markup."""

    def _format_text(self, text: str) -> str:
        return super()._format_text(strip_roles(text))

    def _expand_help(self, action: argparse.Action) -> str:
        return strip_roles(super()._expand_help(action))


class PlainRawDescriptionHelpFormatter(PlainHelpMixin, argparse.RawDescriptionHelpFormatter):
    """:class:`argparse.RawDescriptionHelpFormatter` without reST markup."""
