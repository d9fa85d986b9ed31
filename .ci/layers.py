#!/usr/bin/env python3
"""Layer check of the library crate `tandem` (shared/src).

Each layer is one folder directly under SRC_DIR. A module imports its own
layer or one below it, never one above; within a layer, the imports between
files form no circle. The crate root lib.rs is above every layer: exempt.

  python3 .ci/layers.py [SRC_DIR] [--graph]  check (default shared/src);
                                             --graph also prints every edge
  python3 .ci/layers.py --self-test          the fixtures in .ci/layers-fixtures

Standard library only, so it runs before any toolchain. Paths are read from a
token stream with comments, strings and char literals gone: a doc link or a
message never counts as an import.
"""
import bisect
import os
import re
import sys

# Bottom to top: the order of ARCHITECTURE.md, section "Layers".
LAYERS = ["num", "store", "model", "regress", "job", "uncoordinated",
          "decoupled", "rmc", "strategy", "eval", "deploy"]

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURES = os.path.join(ROOT, ".ci", "layers-fixtures")

# One match per token; whitespace and line comments are skipped in front
# (possessively: no backtracking into a comment at the end of the file).
# `'a'` is a char, `'a` (no closing quote) a lifetime or label.
TOKEN = re.compile(r"""(?:\s++|//[^\n]*+)*+(?:
  (?P<bc>/\*)
| (?P<raw>[bc]?r(?P<hashes>\#*)")
| (?P<str>[bc]?"[^"\\]*(?:\\.[^"\\]*)*")
| (?P<chr>b?'(?:[^'\\\n]|\\(?:x[0-9a-fA-F]{2}|u\{[0-9a-fA-F_]{1,8}\}|.))')
| (?P<lt>'(?:r\#)?[^\W\d]\w*)
| (?P<id>\$?(?:r\#)?[^\W\d]\w*)
| (?P<num>\d\w*)
| (?P<p>::|.))""", re.X | re.S)
COMMENT_EDGE = re.compile(r"/\*|\*/")
ATTR_PATH = re.compile(r"[^\W\d]\w*(?:::[^\W\d]\w*)+")
OPEN, CLOSE = "([{", ")]}"
PATH_HEADS = ("crate", "$crate", "self", "super")
# A test-only item of these kinds ends at its body's `}` ...
BLOCK_ITEMS = {"fn", "mod", "struct", "enum", "union", "trait", "impl", "macro_rules"}
# ... of these at `;` (a brace in them is an expression); others (a field,
# variant, match arm, statement) also at `,`.
SEMI_ITEMS = {"use", "let", "const", "static", "type", "extern"}
# Keywords that start no path: after them `::x` is a global path.
KEYWORDS = {"use", "as", "in", "dyn", "impl", "for", "where", "return", "let",
            "mut", "ref", "move", "else", "match", "if", "while", "pub"}


class LexError(Exception):
    """(offset, message): the file cannot be read as Rust."""


def lex(text):
    """Tokens (kind, text, offset): id, num, p (punctuation), s (the contents
    of a string, kept for attribute paths like serde's `with = "..."`)."""
    toks, pos, n = [], 0, len(text)
    while pos < n:
        m = TOKEN.match(text, pos)
        if not m:
            break  # only whitespace and comments were left
        kind = m.lastgroup
        start, pos = m.start(kind), m.end()
        if kind in ("id", "num"):  # r#name is the identifier `name`
            toks.append((kind, m.group(kind).replace("r#", "", 1), start))
        elif kind == "p":
            if m.group(kind) == '"':
                raise LexError(start, "unterminated string")
            toks.append((kind, m.group(kind), start))
        elif kind == "str":
            toks.append(("s", text[text.index('"', start) + 1:pos - 1], start))
        elif kind == "bc":  # block comments nest
            depth = 1
            while depth:
                e = COMMENT_EDGE.search(text, pos)
                if not e:
                    raise LexError(start, "unterminated block comment")
                depth, pos = depth + (1 if e.group() == "/*" else -1), e.end()
        elif kind in ("raw", "hashes"):  # ends at `"` and as many `#`
            end = text.find('"' + m.group("hashes"), pos)
            if end < 0:
                raise LexError(start, "unterminated raw string")
            toks.append(("s", text[pos:end], start))
            pos = end + 1 + len(m.group("hashes"))
    return toks


def cfg_requires_test(t, i):
    """(whether the cfg predicate at t[i] holds only under test, next i):
    `test`, `all(.., test, ..)`; `any(..)` only if every branch does."""
    name, i = t[i][1], i + 1
    if name in ("all", "any", "not") and t[i][1] == "(":
        args, i = [], i + 1
        while t[i][1] != ")":
            v, i = cfg_requires_test(t, i)
            args.append(v)
            i += t[i][1] == ","
        if name == "all":
            return any(args), i + 1
        return name == "any" and bool(args) and all(args), i + 1
    return name == "test", i + 2 * (t[i][1] == "=")


def is_test_attr(a):
    """a: the tokens between an attribute's brackets."""
    if [x[1] for x in a] in (["test"], ["bench"]):
        return True  # #[test] fns exist only in the test build
    try:
        return a[0][1] == "cfg" and a[1][1] == "(" and cfg_requires_test(a, 2)[0]
    except IndexError:
        return False


class FileScan:
    """One file: the paths its non-test code names, its test-only modules."""

    def __init__(self, text, modpath, modules):
        self.t, self.modpath, self.modules = lex(text), modpath, modules
        self.newlines = [m.start() for m in re.finditer("\n", text)]
        self.uses = []       # (crate-absolute path or None, text, line)
        self.test_mods = []  # module paths declared `#[cfg(test)] mod x;`
        self.errors = []     # (line, message)
        self.all_test = False  # `#![cfg(test)]` at the top
        self.scan()

    def tok(self, i):
        return self.t[i][1] if 0 <= i < len(self.t) else ""

    def line(self, offset):
        return bisect.bisect(self.newlines, offset) + 1

    def close_of(self, i):
        """Index of the bracket closing the one at i."""
        depth = 0
        for j in range(i, len(self.t)):
            if self.t[j][0] == "p" and self.t[j][1] in OPEN:
                depth += 1
            elif self.t[j][0] == "p" and self.t[j][1] in CLOSE:
                depth -= 1
                if not depth:
                    return j
        raise LexError(self.t[i][2], f"unbalanced `{self.t[i][1]}`")

    def skip_item(self, i):
        """Index past the item at i; never past its container's bracket."""
        t, j, kind = self.t, i, None
        while j < len(t) and t[j][0] in ("id", "s"):
            v = t[j][1]
            if v in BLOCK_ITEMS or (v == "extern" and self.tok(j + 1) != "crate"):
                kind = "block"
                break
            if v in SEMI_ITEMS and not (v == "const" and self.tok(j + 1) in
                                        ("fn", "unsafe", "async", "extern")):
                kind = "semi"
                break
            j = self.close_of(j + 1) + 1 if v == "pub" and self.tok(j + 1) == "(" else j + 1
        j = i
        while j < len(t):
            v, punct = t[j][1], t[j][0] == "p"
            if punct and v in OPEN:
                if v == "{" and kind != "semi":
                    return self.close_of(j) + 1
                j = self.close_of(j)
            elif punct and v in CLOSE:
                return j
            elif punct and (v == ";" or (v == "," and kind is None)):
                return j + 1
            j += 1
        return j

    def parse_path(self, i, prefix):
        """The path or use tree at t[i]: ([(segments, offset)], next i).
        `a::{b, c::*}` gives a::b and a::c::*; `{self}` names the prefix."""
        segs, at = list(prefix), self.t[i][2] if i < len(self.t) else 0
        while True:
            v = self.tok(i)
            if v == "{":
                out, i = [], i + 1
                while i < len(self.t) and self.tok(i) != "}":
                    if self.tok(i) == ",":
                        i += 1
                        continue
                    sub, i = self.parse_path(i, segs)
                    out += sub
                return out, i + 1
            if v == "*":  # kept as a segment: no module is named `*`
                return [(segs + ["*"], at)], i + 1
            if i >= len(self.t) or self.t[i][0] != "id":
                return [(segs, at)], i
            if not (v == "self" and segs):
                segs.append(v)
            at, i = self.t[i][2], i + 1
            if self.tok(i) == "::" and self.tok(i + 1) not in ("<", ""):
                i += 1
                continue
            return [(segs, at)], i + 2 * (self.tok(i) == "as")

    def add_path(self, segs, at, cur):
        """Record a path, made crate-absolute from `cur` (the module, inline
        ones included, that the path is written in)."""
        head, rest = segs[0], segs[1:]
        base = [] if head in ("crate", "$crate") else list(cur)
        if head == "super":
            rest = segs
        elif head not in PATH_HEADS:
            rest = segs  # a child module of cur, named bare
        while rest and rest[0] == "super":
            base, rest = (base[:-1], rest[1:]) if base else (None, [])
        path = None if base is None else tuple(base + rest)
        self.uses.append((path, "::".join(segs), self.line(at)))

    def attribute(self, i, cur, pending):
        """Read the attribute at t[i] (`#`); returns (next i, test-only?)."""
        b = i + 1 + (self.tok(i + 1) == "!")
        e = self.close_of(b)
        a = self.t[b + 1:e]
        if a and a[0][1] == "path" and self.tok(b + 2) == "=":
            self.errors.append((self.line(self.t[i][2]), "#[path] on a module: "
                                "this check finds a module's file by location"))
        for k in range(2, len(a)):  # serde(with = "crate::x::y") and the like
            if a[k][0] == "s" and a[k - 1][1] == "=" and a[k - 2][1] != "doc" \
                    and ATTR_PATH.fullmatch(a[k][1]):
                segs = a[k][1].split("::")
                if segs[0] in PATH_HEADS or cur + (segs[0],) in self.modules:
                    pending.append((segs, a[k][2], cur))
        return e + 1, is_test_attr(a)

    def scan(self):
        t, i, depth, mods = self.t, 0, 0, []  # mods: open inline `mod x {`
        pending, test_item, first = [], False, True  # pending: attr paths
        while i < len(t):
            kind, v, at = t[i]
            cur = self.modpath + tuple(name for name, _ in mods)
            if v == "#" and (self.tok(i + 1) == "[" or self.tok(i + 1) + self.tok(i + 2) == "!["):
                inner = self.tok(i + 1) == "!"
                i, test = self.attribute(i, cur, pending)
                if test and inner and first:
                    self.all_test = True
                    return
                test_item |= test and not inner
                continue
            first = False
            if test_item:  # skip the whole test-only item
                j = i
                while self.tok(j) in ("pub", "(", "crate", "super", ")"):
                    j += 1
                if self.tok(j) == "mod" and self.tok(j + 2) in (";", "{"):
                    self.test_mods.append(cur + (self.tok(j + 1),))  # its files too
                i, test_item, pending = self.skip_item(i), False, []
                continue
            for segs, a, c in pending:
                self.add_path(segs, a, c)
            pending, nxt = [], self.tok(i + 1)
            if v == "{":
                depth += 1
            elif v == "}":
                if mods and mods[-1][1] == depth:
                    mods.pop()
                depth -= 1
            elif v == "mod" and self.tok(i + 2) == "{":
                depth += 1
                mods.append((nxt, depth))
                i += 3
                continue
            elif v == "extern" and nxt == "crate" and self.tok(i + 2) in ("self", "tandem"):
                self.errors.append((self.line(at), f"`extern crate {self.tok(i + 2)}`: "
                                    "an alias of the crate would hide imports"))
            elif v in ("crate", "$crate") and nxt == "as":
                self.errors.append((self.line(at), f"`{v} as`: an alias of the crate "
                                    "root would hide imports"))
            elif kind == "id" and nxt == "::" and v not in KEYWORDS:
                prev = self.tok(i - 1)
                glob = prev == "::" and (i < 2 or self.tok(i - 2) in KEYWORDS or (
                    t[i - 2][0] != "id" and self.tok(i - 2) not in ">)"))
                if (prev in ("::", ".") and not glob) or (
                        prev == "in" and self.tok(i - 2) == "("):
                    i += 1  # the tail of a path, or `pub(in crate::x)`
                    continue
                paths, i = self.parse_path(i, [])
                if v == "tandem":
                    self.errors.append((self.line(at), "`tandem::` names the "
                                        "library from inside itself: use crate::"))
                elif not glob and (v in PATH_HEADS or cur + (v,) in self.modules):
                    for segs, a in paths:
                        self.add_path(segs, a, cur)
                continue
            i += 1


def module_of(rel):
    """SRC_DIR-relative file -> module path: model/mod.rs -> (model,)."""
    parts = rel[:-3].split(os.sep)
    return tuple(parts[:-1] if parts[-1] == "mod" or parts == ["lib"] else parts)


def check(src):
    """(violations, edges {(from, to): (file, line, path)}, checked modules)."""
    shown = os.path.relpath(src, ROOT) if os.path.abspath(src).startswith(ROOT + os.sep) else src
    files, violations = {}, []
    for d, dirs, names in os.walk(src):
        dirs.sort()
        for rel in sorted(os.path.relpath(os.path.join(d, n), src)
                          for n in names if n.endswith(".rs")):
            if module_of(rel) in files.values():  # x.rs and x/mod.rs
                violations.append(f"{shown}/{rel}: a second file of module "
                                  f"`{'::'.join(module_of(rel))}`")
            files[rel] = module_of(rel)
    modules = {()} | {mp[:k] for mp in files.values() for k in range(1, len(mp) + 1)}
    scans = {}
    for rel, mp in files.items():
        with open(os.path.join(src, rel), encoding="utf-8") as f:
            text = f.read()
        try:
            scans[rel] = FileScan(text, mp, modules)
        except LexError as e:
            line = text.count("\n", 0, e.args[0]) + 1
            violations.append(f"{shown}/{rel}:{line}: cannot parse: {e.args[1]}")
    # Test-only: declared under cfg(test), with every module below it.
    tests = [m for s in scans.values() for m in s.test_mods]
    tests += [s.modpath for s in scans.values() if s.all_test]
    edges, checked, bad, seen = {}, set(), set(), set()
    for rel, mp in files.items():
        s, where = scans.get(rel), f"{shown}/{rel}"
        if not s or any(mp[:len(p)] == p for p in tests):
            continue  # unreadable (reported) or test code
        violations += [f"{where}:{line}: {msg}" for line, msg in s.errors]
        if not mp:
            continue  # the root: its paths may name anything
        if mp[0] not in LAYERS:
            if os.sep not in rel:
                violations.append(f"{where}: file outside any layer folder")
            elif mp[0] not in bad:
                bad.add(mp[0])
                violations.append(f"{shown}/{mp[0]}/: folder is not a layer ({', '.join(LAYERS)})")
            continue
        checked.add(mp)
        for path, text, line in s.uses:
            if path is None:
                violations.append(f"{where}:{line}: `{text}` goes above the crate root")
                continue
            to = max((path[:k] for k in range(len(path) + 1) if path[:k] in modules), key=len)
            if not to:  # the root would hide where the item lives
                violations.append(f"{where}:{line}: `{text}` uses the crate root's re-export "
                                  f"`crate::{path[0] if path else '*'}`; "
                                  "name the layer path instead")
            elif to != mp and to[0] in LAYERS:  # else itself, or reported
                edges.setdefault((mp, to), (where, line, text))
                if LAYERS.index(to[0]) > LAYERS.index(mp[0]) and (rel, line, to) not in seen:
                    seen.add((rel, line, to))
                    violations.append(f"{where}:{line}: `{text}` — layer {mp[0]} "
                                      f"imports layer {to[0]} above it")
    return violations + circles(edges, files), edges, checked


def circles(edges, files):
    """One violation per set of same-layer files that reach each other,
    showing its shortest circle through its first file."""
    graph, prevs = {}, {}
    for a, b in sorted(edges):
        if a[0] == b[0]:
            graph.setdefault(a, []).append(b)
    for v in graph:  # breadth first from every file (the graphs are small)
        prev, frontier = prevs.setdefault(v, {}), [v]
        while frontier:
            u = frontier.pop(0)
            for w in graph.get(u, []):
                if w not in prev:
                    prev[w] = u
                    frontier.append(w)
    out, done, names = [], set(), {mp: rel for rel, mp in files.items()}
    for v in sorted(graph):
        if v in done or v not in prevs[v]:
            continue
        group = sorted(w for w in prevs[v] if v in prevs.get(w, {}))
        done.update(group)
        hops, w = [], v
        while not hops or w != v:  # walk the shortest circle back to v
            hops.append("{}:{} `{}`".format(*edges[(prevs[v][w], w)]))
            w = prevs[v][w]
        out.append(f"circle in layer {v[0]}: " + " -> ".join(reversed(hops))
                   + f" (files: {', '.join(names.get(m, '::'.join(m)) for m in group)})")
    return out


# What the clean fixture must yield: a check that finds no path at all would
# pass `clean` too, so its edges are pinned.
CLEAN_EDGES = ["eval -> model::config", "eval -> model::units", "eval -> num",
               "eval -> num::consts", "model::config -> num", "model::config -> num::angle",
               "model::config -> num::consts", "model::units -> model::config",
               "model::units -> num::consts", "num -> num::consts"]


def self_test():
    cases = {"upward": ["upward/model/config.rs:38:", "`crate::eval::WIDTH`",
                        "layer model imports layer eval above it"],
             "circle": ["circle in layer model", "model/a.rs:1", "model/b.rs:4"],
             "clean": None}  # fixture: what its one violation names, or None
    ok = True
    for name, want in cases.items():
        violations, edges, checked = check(os.path.join(FIXTURES, name))
        if want is None:
            got = [f"{'::'.join(a)} -> {'::'.join(b)}" for a, b in sorted(edges)]
            good = not violations and got == CLEAN_EDGES
            what = (f"passes as expected ({len(checked)} files, {len(edges)} edges)" if good
                    else f"WRONG: expected no violation and edges {CLEAN_EDGES}, got {got}")
        else:
            good = len(violations) == 1 and all(w in violations[0] for w in want)
            what = "rejected as expected" if good else f"WRONG: expected one violation with {want}"
        ok &= good
        print(f"self-test {name}: {what}" + "".join(f"\n    {v}" for v in violations))
    print("self-test: ok" if ok else "self-test: FAILED")
    return 0 if ok else 1


def main(argv):
    args = [a for a in argv if not a.startswith("--")]
    flags = set(argv) - set(args)
    if flags - {"--graph", "--self-test"} or len(args) > 1:
        print(__doc__, file=sys.stderr)
        return 2
    if "--self-test" in flags:
        return self_test()
    src = args[0] if args else os.path.join(ROOT, "shared", "src")
    if not os.path.isdir(src):
        print(f"layers: no folder {src}", file=sys.stderr)
        return 2
    violations, edges, checked = check(src)
    if "--graph" in flags:
        for (a, b), where in sorted(edges.items()):
            print(f"{'::'.join(a)} -> {'::'.join(b)}    ({where[0]}:{where[1]} `{where[2]}`)")
    print("\n".join(violations + [f"layers: {len(violations)} violation(s)"]) if violations else
          f"layers: {len(checked)} files, {len({m[0] for m in checked})} layers, "
          f"{len(edges)} edges, no upward edge, no circle")
    return 1 if violations else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
