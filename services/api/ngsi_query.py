"""The NGSI-LD query language (``q``) over entities in their keyValues form.

What is implemented (ETSI GS CIM 009, the query language):

- a term is an attribute path (``status``, ``location.type``) alone, true when the entity
  has it, or compared with a value: ``==``, ``!=``, ``<``, ``<=``, ``>``, ``>=``;
- a value is a quoted string (``"free"``), a number, ``true`` / ``false``, or an unquoted
  word (taken as a string); after ``==`` or ``!=`` also a list (``"free","closed"``: equal
  to one of them) or a range (``10..20``, ends included);
- terms combine with ``;`` (and) and ``|`` (or), ``;`` binding tighter, with parentheses.

Parentheses nest at most ``MAX_DEPTH`` deep. A list or an array attribute equals a value
when one of its items does. Comparing values
of different kinds (a number with a string) is false. Anything else (``~=`` patterns,
``[...]`` compound paths, trailing text) is a ``QueryError`` naming where it failed.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

__all__ = ["MAX_DEPTH", "QueryError", "compile_query"]

MAX_DEPTH = 16

Predicate = Callable[[Mapping[str, Any]], bool]

_TOKEN = re.compile(
    r"""\s*(?:
        (?P<op>==|!=|<=|>=|<|>)
      | (?P<paren>[()])
      | (?P<logic>[;|])
      | (?P<string>"(?:[^"\\]|\\.)*")
      | (?P<range>\.\.)
      | (?P<comma>,)
      | (?P<word>[^\s()=!<>;|",]+?(?=\.\.|[\s()=!<>;|",]|$))
    )""",
    re.VERBOSE,
)
_NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
_PATH = re.compile(r"[A-Za-z_@][\w@:-]*(?:\.[A-Za-z_@][\w@:-]*)*")


class QueryError(ValueError):
    """A ``q`` this API cannot read, with where it failed."""


@dataclass(frozen=True, slots=True)
class _Tok:
    kind: str
    text: str
    at: int


def _tokens(q: str) -> list[_Tok]:
    out: list[_Tok] = []
    pos = 0
    while pos < len(q):
        if q[pos:].strip() == "":
            break
        m = _TOKEN.match(q, pos)
        if m is None or m.end() == pos:
            raise QueryError(f"q: cannot read {q[pos : pos + 20]!r} at {pos}")
        kind = m.lastgroup
        assert kind is not None
        out.append(_Tok(kind, m.group(kind), m.start(kind)))
        pos = m.end()
    return out


def _literal(tok: _Tok) -> object:
    if tok.kind == "string":
        return re.sub(r"\\(.)", r"\1", tok.text[1:-1])
    if tok.kind != "word":
        raise QueryError(f"q: a value expected at {tok.at}, not {tok.text!r}")
    if tok.text in ("true", "false"):
        return tok.text == "true"
    if _NUMBER.fullmatch(tok.text):
        return float(tok.text)
    return tok.text


def _get(entity: Mapping[str, Any], path: str) -> tuple[bool, object]:
    value: object = entity
    for part in path.split("."):
        if not isinstance(value, Mapping) or part not in value:
            return False, None
        value = value[part]
    return True, value


def _same_kind(a: object, b: object) -> bool:
    num = (int, float)
    if isinstance(a, bool) or isinstance(b, bool):
        return isinstance(a, bool) and isinstance(b, bool)
    return (isinstance(a, num) and isinstance(b, num)) or (
        isinstance(a, str) and isinstance(b, str)
    )


def _compare(op: str, have: object, want: object) -> bool:
    if not _same_kind(have, want):
        return op == "!="
    h: Any = have
    w: Any = want
    if op == "==":
        return bool(h == w)
    if op == "!=":
        return bool(h != w)
    if op == "<":
        return bool(h < w)
    if op == "<=":
        return bool(h <= w)
    if op == ">":
        return bool(h > w)
    return bool(h >= w)


class _Parser:
    def __init__(self, q: str) -> None:
        self.toks = _tokens(q)
        self.i = 0
        self.depth = 0

    def peek(self) -> _Tok | None:
        return self.toks[self.i] if self.i < len(self.toks) else None

    def take(self) -> _Tok:
        tok = self.peek()
        if tok is None:
            raise QueryError("q: ends too early")
        self.i += 1
        return tok

    def parse(self) -> Predicate:
        if not self.toks:
            raise QueryError("q: empty")
        pred = self.any_of()
        tok = self.peek()
        if tok is not None:
            raise QueryError(f"q: unexpected {tok.text!r} at {tok.at}")
        return pred

    def _joined(
        self, sep: str, part: Callable[[], Predicate], combine: Callable[[Any], bool]
    ) -> Predicate:
        """``part`` (``sep`` ``part``)*, the parts' predicates combined by ``combine``."""
        terms = [part()]
        while (tok := self.peek()) is not None and tok.kind == "logic" and tok.text == sep:
            self.take()
            terms.append(part())
        if len(terms) == 1:
            return terms[0]
        return lambda e: combine(t(e) for t in terms)

    def any_of(self) -> Predicate:  # a | b | ...
        return self._joined("|", self.all_of, any)

    def all_of(self) -> Predicate:  # a ; b ; ... (binds tighter)
        return self._joined(";", self.term, all)

    def term(self) -> Predicate:
        tok = self.take()
        if tok.kind == "paren" and tok.text == "(":
            self.depth += 1
            if self.depth > MAX_DEPTH:
                raise QueryError(f"q: parentheses nested deeper than {MAX_DEPTH} at {tok.at}")
            inner = self.any_of()
            self.depth -= 1
            close = self.take()
            if close.text != ")":
                raise QueryError(f"q: ')' expected at {close.at}")
            return inner
        if tok.kind != "word" or not _PATH.fullmatch(tok.text):
            raise QueryError(f"q: an attribute expected at {tok.at}, not {tok.text!r}")
        path = tok.text
        op = self.peek()
        if op is None or op.kind != "op":
            return lambda e: _get(e, path)[0]
        self.take()
        first = _literal(self.take())
        nxt = self.peek()
        if op.text in ("==", "!=") and nxt is not None and nxt.kind == "range":
            self.take()
            last = _literal(self.take())
            inside = self._range(path, first, last)
            return inside if op.text == "==" else (lambda e: _get(e, path)[0] and not inside(e))
        values = [first]
        while op.text in ("==", "!=") and (nxt := self.peek()) is not None and nxt.kind == "comma":
            self.take()
            values.append(_literal(self.take()))
        return self._comparison(path, op.text, values)

    @staticmethod
    def _range(path: str, lo: object, hi: object) -> Predicate:
        def inside(e: Mapping[str, Any]) -> bool:
            found, have = _get(e, path)
            items = have if isinstance(have, list) else [have]
            return found and any(
                _same_kind(h, lo) and _compare(">=", h, lo) and _compare("<=", h, hi) for h in items
            )

        return inside

    @staticmethod
    def _comparison(path: str, op: str, values: list[object]) -> Predicate:
        def match(e: Mapping[str, Any]) -> bool:
            found, have = _get(e, path)
            if not found:
                return False
            items = have if isinstance(have, list) else [have]
            if op == "!=":
                return not any(_compare("==", h, v) for h in items for v in values)
            return any(_compare(op, h, v) for h in items for v in values)

        return match


def compile_query(q: str) -> Predicate:
    """A predicate over keyValues entities for ``q``; ``QueryError`` if it is not one."""
    return _Parser(q).parse()
