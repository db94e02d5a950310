#!/usr/bin/env python3
"""Import loops between the modules of each crate of the workspace.

    python3 tools/import_loops.py              # report the loops, exit 1 if there is one
    python3 tools/import_loops.py --all        # every loop, not only each group's shortest
    python3 tools/import_loops.py --dot        # the module graph in Graphviz DOT
    python3 tools/import_loops.py --with-tests # count #[cfg(test)] modules' imports too
    python3 tools/import_loops.py --self-test  # check this script on small fixtures

Each crate (the root `src/` and every `crates/*/src`) is read as a tree of modules: a file
`a/b.rs` or `a/b/mod.rs` is module `a::b`, an inline `mod c { … }` is a child of its file's
module. Every path the code names that starts at `crate::`, `super::` or `self::` (in `use`
trees, braces expanded, and in expressions and types) is resolved as far as it walks down
module names; comments, strings and `#[cfg(test)]` modules are left out (unless
`--with-tests`).

At every level of the tree the siblings under one parent form a graph: an edge A → B when any
code inside A (its files, its submodules) names something inside B. A path to an item of an
ancestor's own file is not an edge between siblings. Each elementary cycle of these graphs is
reported as its chain of modules, with the first file:line that makes each edge; loops are
grouped by the strongly connected set of modules they run through (cutting every loop of a
group means cutting that set apart).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
from dataclasses import dataclass, field

IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
# How many elementary cycles are listed per strongly connected group (the shortest first)
# before the rest is counted only, and the most counted: a dense group has exponentially many.
SHOWN_PER_GROUP = 12
COUNTED_PER_GROUP = 2000


# ---------------------------------------------------------------------------------------------
# Lexing: Rust source without comments, strings and character literals, as tokens with lines.


def strip(source: str) -> str:
    """Replaces comments, string, byte-string, raw-string and char literals by spaces, keeping
    newlines so that line numbers stay right."""
    out = []
    i, n = 0, len(source)

    def blank(text: str) -> str:
        return "".join("\n" if c == "\n" else " " for c in text)

    while i < n:
        c = source[i]
        nxt = source[i + 1] if i + 1 < n else ""
        if c == "/" and nxt == "/":
            j = source.find("\n", i)
            j = n if j < 0 else j
            out.append(blank(source[i:j]))
            i = j
        elif c == "/" and nxt == "*":
            depth, j = 1, i + 2
            while j < n and depth:
                if source.startswith("/*", j):
                    depth, j = depth + 1, j + 2
                elif source.startswith("*/", j):
                    depth, j = depth - 1, j + 2
                else:
                    j += 1
            out.append(blank(source[i:j]))
            i = j
        elif c in "rb" and re.match(r"(?:br|r)#*\"", source[i:i + 260]) and not (
            i > 0 and (source[i - 1].isalnum() or source[i - 1] == "_")
        ):
            m = re.match(r"(?:br|r)(#*)\"", source[i:])
            hashes = m.group(1)
            end = source.find('"' + hashes, i + m.end())
            j = n if end < 0 else end + 1 + len(hashes)
            out.append(blank(source[i:j]))
            i = j
        elif c == '"' or (c == "b" and nxt == '"' and not (i > 0 and (source[i - 1].isalnum() or source[i - 1] == "_"))):
            j = i + (2 if c == "b" else 1)
            while j < n and source[j] != '"':
                j += 2 if source[j] == "\\" else 1
            out.append(blank(source[i:j + 1]))
            i = j + 1
        elif c == "'":
            # A char literal ('x', '\n', '\u{1F600}'), not a lifetime ('a).
            m = re.match(r"'(?:\\(?:x[0-9a-fA-F]{2}|u\{[0-9a-fA-F]+\}|.)|[^\\'\n])'", source[i:])
            if m:
                out.append(blank(m.group(0)))
                i += m.end()
            else:
                out.append(c)
                i += 1
        else:
            out.append(c)
            i += 1
    return "".join(out)


@dataclass
class Token:
    text: str
    line: int


def tokens(source: str) -> list[Token]:
    result = []
    line = 1
    i, n = 0, len(source)
    while i < n:
        c = source[i]
        if c == "\n":
            line += 1
            i += 1
        elif c.isspace():
            i += 1
        elif c == "$" and IDENT.match(source, i + 1):
            m = IDENT.match(source, i + 1)
            result.append(Token("$" + m.group(0), line))
            i = m.end()
        elif IDENT.match(source, i):
            m = IDENT.match(source, i)
            result.append(Token(m.group(0), line))
            i = m.end()
        elif source.startswith("::", i):
            result.append(Token("::", line))
            i += 2
        else:
            result.append(Token(c, line))
            i += 1
    return result


# ---------------------------------------------------------------------------------------------
# A crate's modules and the paths its code names.


@dataclass
class Ref:
    """Module `source` names `path` (relative to `source`, as written) at file:line."""

    source: tuple[str, ...]
    path: list[str]
    file: str
    line: int


@dataclass
class Crate:
    name: str
    src: str
    modules: set[tuple[str, ...]] = field(default_factory=lambda: {()})
    refs: list[Ref] = field(default_factory=list)


def file_module(rel: str) -> tuple[str, ...] | None:
    """`a/b.rs` and `a/b/mod.rs` → ("a", "b"); the crate roots → (); `bin/` targets → None."""
    parts = rel.replace(os.sep, "/").split("/")
    if parts[0] == "bin":
        return None
    if parts == ["lib.rs"] or parts == ["main.rs"]:
        return ()
    if parts[-1] == "mod.rs":
        return tuple(parts[:-1])
    return tuple(parts[:-1]) + (parts[-1][:-3],)


def expand_use(toks: list[Token], i: int) -> tuple[list[tuple[list[str], int]], int]:
    """Expands the use tree at toks[i] (after `use`) into its paths; returns them and the index
    after the closing `;`."""
    paths: list[tuple[list[str], int]] = []

    def tree(i: int, prefix: list[str]) -> int:
        path = list(prefix)
        line = toks[i].line if i < len(toks) else 0
        while i < len(toks):
            t = toks[i].text
            if t == "{":
                i += 1
                while i < len(toks) and toks[i].text != "}":
                    i = tree(i, path)
                    if i < len(toks) and toks[i].text == ",":
                        i += 1
                return i + 1
            if t == "::":
                i += 1
                continue
            if t == "*":
                paths.append((path, line))
                return i + 1
            if IDENT.fullmatch(t) or t.startswith("$"):
                if t == "self" and path:
                    # `a::{self}` names `a` itself.
                    i += 1
                    continue
                path.append(t)
                i += 1
                if i < len(toks) and toks[i].text == "as":
                    i += 2
                continue
            break
        paths.append((path, line))
        return i

    i = tree(i, [])
    while i < len(toks) and toks[i].text != ";":
        i += 1
    return paths, i + 1


def scan_file(crate: Crate, path: str, module: tuple[str, ...], with_tests: bool) -> None:
    with open(path, encoding="utf-8") as f:
        toks = tokens(strip(f.read()))
    rel = os.path.relpath(path)
    # (module path, brace depth outside its block, is test-only)
    stack: list[tuple[tuple[str, ...], int, bool]] = [(module, 0, False)]
    depth = 0
    i = 0
    while i < len(toks):
        t = toks[i].text
        if t == "{":
            depth += 1
        elif t == "}":
            depth -= 1
            if len(stack) > 1 and stack[-1][1] == depth:
                stack.pop()
        elif t == "mod" and i + 2 < len(toks) and IDENT.fullmatch(toks[i + 1].text) and toks[i + 2].text == "{":
            test_only = stack[-1][2] or cfg_test_before(toks, i)
            child = stack[-1][0] + (toks[i + 1].text,)
            crate.modules.add(child)
            # Recorded at the depth outside its block: the module ends at the `}` that brings
            # the depth back there, not at the end of its first inner block.
            stack.append((child, depth, test_only))
            depth += 1
            i += 3
            continue
        elif t == "mod" and i + 2 < len(toks) and IDENT.fullmatch(toks[i + 1].text) and toks[i + 2].text == ";":
            crate.modules.add(stack[-1][0] + (toks[i + 1].text,))
        elif t == "use" and (i == 0 or toks[i - 1].text != "$"):
            paths, after = expand_use(toks, i + 1)
            if with_tests or not stack[-1][2]:
                for p, line in paths:
                    if p and p[0] in ("crate", "super", "self"):
                        crate.refs.append(Ref(stack[-1][0], p, rel, line))
                    elif p:
                        # A bare `use child::…` names a child module (or another crate).
                        crate.refs.append(Ref(stack[-1][0], ["self"] + p, rel, line))
            i = after
            continue
        elif t in ("crate", "super", "self") and i + 1 < len(toks) and toks[i + 1].text == "::":
            prev = toks[i - 1].text if i > 0 else ""
            if prev != "::" and prev != "in" and not prev.startswith("$"):
                p, j = [t], i + 1
                while j + 1 < len(toks) and toks[j].text == "::" and (
                    IDENT.fullmatch(toks[j + 1].text)
                ):
                    p.append(toks[j + 1].text)
                    j += 2
                if with_tests or not stack[-1][2]:
                    crate.refs.append(Ref(stack[-1][0], p, rel, toks[i].line))
                i = j
                continue
        i += 1


def cfg_test_before(toks: list[Token], i: int) -> bool:
    """Whether the `mod` at toks[i] carries `#[cfg(test)]` (possibly after `pub` or other
    attributes)."""
    j = i - 1
    while j >= 0 and toks[j].text in ("pub", "(", ")", "crate", "super"):
        j -= 1
    while j >= 0 and toks[j].text == "]":
        k = j
        while k >= 0 and toks[k].text != "#":
            k -= 1
        attr = "".join(t.text for t in toks[k:j + 1])
        if attr == "#[cfg(test)]":
            return True
        j = k - 1
    return False


def read_crate(name: str, src: str, with_tests: bool) -> Crate:
    crate = Crate(name, src)
    files = []
    for dirpath, _, names in os.walk(src):
        for n in names:
            if n.endswith(".rs"):
                full = os.path.join(dirpath, n)
                module = file_module(os.path.relpath(full, src))
                if module is not None:
                    files.append((full, module))
                    for k in range(1, len(module) + 1):
                        crate.modules.add(module[:k])
    for full, module in sorted(files):
        scan_file(crate, full, module, with_tests)
    return crate


def resolve(crate: Crate, ref: Ref) -> tuple[str, ...] | None:
    """The deepest module of `crate` the path walks into, or None if it leaves the crate."""
    path = ref.path
    if path[0] == "crate":
        at: tuple[str, ...] = ()
        rest = path[1:]
    else:
        at = ref.source
        rest = path
        while rest and rest[0] in ("super", "self"):
            if rest[0] == "super":
                if not at:
                    return None
                at = at[:-1]
            rest = rest[1:]
    for seg in rest:
        if at + (seg,) in crate.modules:
            at = at + (seg,)
        else:
            break
    return at


# ---------------------------------------------------------------------------------------------
# The sibling graphs and their cycles.


@dataclass
class Edge:
    where: str  # the first file:line that makes it
    count: int = 1


def sibling_graphs(crate: Crate) -> dict[tuple[str, ...], dict[str, dict[str, Edge]]]:
    """parent module → {child A → {child B → edge}}."""
    graphs: dict[tuple[str, ...], dict[str, dict[str, Edge]]] = {}
    for ref in sorted(crate.refs, key=lambda r: (r.file, r.line)):
        target = resolve(crate, ref)
        if target is None:
            continue
        s, t = ref.source, target
        k = 0
        while k < len(s) and k < len(t) and s[k] == t[k]:
            k += 1
        if k == len(s) or k == len(t):
            continue  # inside its own subtree, or an item of an ancestor's own file
        parent, a, b = s[:k], s[k], t[k]
        edges = graphs.setdefault(parent, {}).setdefault(a, {})
        if b in edges:
            edges[b].count += 1
        else:
            edges[b] = Edge(f"{ref.file}:{ref.line}")
    return graphs


def strongly_connected(graph: dict[str, dict[str, Edge]]) -> list[list[str]]:
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    groups: list[list[str]] = []
    nodes = sorted(set(graph) | {b for e in graph.values() for b in e})

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, {})):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(sorted(group))

    for v in nodes:
        if v not in index:
            visit(v)
    return sorted(groups)


def cycles_in(graph: dict[str, dict[str, Edge]], group: list[str]) -> tuple[list[list[str]], bool]:
    """The elementary cycles within `group`, each starting at its smallest node (so each is
    listed once), shortest first; and whether the search stopped at COUNTED_PER_GROUP."""
    members = set(group)
    found: list[list[str]] = []
    cut = False
    for start in group:
        allowed = {m for m in members if m >= start}
        path = [start]

        def walk(v: str) -> None:
            nonlocal cut
            for w in sorted(graph.get(v, {})):
                if len(found) >= COUNTED_PER_GROUP:
                    cut = True
                    return
                if w == start:
                    found.append(list(path))
                elif w in allowed and w not in path:
                    path.append(w)
                    walk(w)
                    path.pop()

        walk(start)
    found.sort(key=lambda c: (len(c), c))
    return found, cut


def module_name(crate: Crate, parent: tuple[str, ...], child: str) -> str:
    return "::".join((crate.name,) + parent + (child,))


def report(crates: list[Crate], out, show_all: bool = False) -> int:
    loops = 0
    groups = 0
    for crate in crates:
        for parent, graph in sorted(sibling_graphs(crate).items()):
            for group in strongly_connected(graph):
                cycles, cut = cycles_in(graph, group)
                groups += 1
                loops += len(cycles)
                where = "::".join((crate.name,) + parent)
                count = f"{len(cycles)}{'+' if cut else ''}"
                print(f"{count} loop(s) among {len(group)} modules of {where}: {', '.join(group)}", file=out)
                shown = cycles if show_all else cycles[:SHOWN_PER_GROUP]
                for cycle in shown:
                    chain = cycle + [cycle[0]]
                    names = " → ".join(module_name(crate, parent, m) for m in chain)
                    print(f"  loop: {names}", file=out)
                    for a, b in zip(chain, chain[1:]):
                        e = graph[a][b]
                        more = f" (and {e.count - 1} more)" if e.count > 1 else ""
                        print(f"      {a} → {b}: {e.where}{more}", file=out)
                if len(shown) < len(cycles):
                    print(f"  … {len(cycles) - len(shown)} longer loop(s) not listed (--all lists them)", file=out)
    if loops:
        print(f"{loops} import loop(s) in {groups} group(s) of modules", file=out)
    else:
        print("no import loops", file=out)
    return 1 if loops else 0


def dot(crates: list[Crate], out) -> None:
    print("digraph modules {", file=out)
    print("  rankdir=LR; node [shape=box, fontname=monospace];", file=out)
    for crate in crates:
        for parent, graph in sorted(sibling_graphs(crate).items()):
            in_loop = {m for g in strongly_connected(graph) for m in g}
            for a in sorted(graph):
                for b in sorted(graph[a]):
                    style = ' [color=red]' if a in in_loop and b in in_loop else ""
                    print(
                        f'  "{module_name(crate, parent, a)}" -> "{module_name(crate, parent, b)}"{style};',
                        file=out,
                    )
    print("}", file=out)


def workspace_crates(root: str, with_tests: bool) -> list[Crate]:
    crates = []
    if os.path.isdir(os.path.join(root, "src")):
        crates.append(read_crate(package_name(root) or "root", os.path.join(root, "src"), with_tests))
    crates_dir = os.path.join(root, "crates")
    if os.path.isdir(crates_dir):
        for name in sorted(os.listdir(crates_dir)):
            src = os.path.join(crates_dir, name, "src")
            if os.path.isdir(src):
                crates.append(read_crate(package_name(os.path.join(crates_dir, name)) or name, src, with_tests))
    return crates


def package_name(dir: str) -> str | None:
    """The package's name from its Cargo.toml (`[package]` `name`), with `-` as `_`."""
    try:
        with open(os.path.join(dir, "Cargo.toml"), encoding="utf-8") as f:
            text = f.read()
    except OSError:
        return None
    m = re.search(r"^\[package\][^\[]*?^name\s*=\s*\"([^\"]+)\"", text, re.M | re.S)
    return m.group(1).replace("-", "_") if m else None


# ---------------------------------------------------------------------------------------------
# Self-test on fixtures.

FIXTURE = {
    "Cargo.toml": '[package]\nname = "fix"\n',
    "src/lib.rs": "pub mod a;\npub mod b;\npub mod c;\npub mod v;\npub mod quiet;\n",
    # a → b by a use tree with braces; b → a by a path in an expression.
    "src/a.rs": "use crate::{b::Thing, c};\npub struct A;\n",
    "src/b.rs": "pub struct Thing;\npub fn f() -> usize { let _ = crate::a::A; 0 }\n",
    # c names a and b only in comments, strings, a char and a test module: no edges.
    "src/c.rs": (
        "// crate::a::A\n/* crate::b::Thing /* nested crate::a */ */\n"
        "pub const S: &str = \"crate::a::A\";\npub const R: &str = r#\"crate::b\"#;\n"
        "pub const Q: char = '\"';\npub fn g<'a>(x: &'a str) -> &'a str { x }\n"
        "#[cfg(test)]\nmod tests {\n    use crate::a::A;\n    fn setup() {}\n"
        "    #[test]\n    fn t() { setup(); let _ = crate::b::Thing; }\n}\n"
    ),
    # v::x ↔ v::y one level down, through super:: and self:: from v's own file; v::x also
    # names an item of v's own file (an ancestor: not a sibling edge).
    "src/v/mod.rs": "pub mod x;\npub mod y;\npub struct Shared;\npub use self::x::X;\n",
    "src/v/x.rs": "use super::y::Y;\nuse super::Shared;\npub struct X;\n",
    "src/v/y/mod.rs": "pub mod deep;\npub struct Y;\n",
    "src/v/y/deep.rs": "pub fn h() { let _ = super::super::x::X; }\n",
    # An inline module whose `super` is its file's module.
    "src/quiet.rs": "pub struct Q;\nmod inner {\n    use super::Q;\n    fn k() -> Option<Q> { None }\n}\n",
    "crates/other/Cargo.toml": '[package]\nname = "other-crate"\n',
    "crates/other/src/lib.rs": "pub mod p;\npub mod q;\n",
    "crates/other/src/p.rs": "use crate::q::Q;\npub struct P(pub Q);\n",
    "crates/other/src/q.rs": "pub struct Q;\n",
}


def self_test() -> int:
    import io

    failures = []
    script = os.path.abspath(__file__)

    def check(what: str, ok: bool, detail: str = "") -> None:
        if not ok:
            failures.append(f"{what}: {detail}")

    with tempfile.TemporaryDirectory() as root:
        for rel, text in FIXTURE.items():
            path = os.path.join(root, rel)
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(path, "w", encoding="utf-8") as f:
                f.write(text)
        cwd = os.getcwd()
        os.chdir(root)
        try:
            crates = workspace_crates(".", with_tests=False)
            check("crates read", [c.name for c in crates] == ["fix", "other_crate"], str([c.name for c in crates]))
            fix = crates[0]
            graphs = sibling_graphs(fix)
            top = {a: sorted(e) for a, e in graphs.get((), {}).items()}
            check("top-level edges", top == {"a": ["b", "c"], "b": ["a"]}, str(top))
            check("a → b at its use", graphs[()]["a"]["b"].where == "src/a.rs:1", graphs[()]["a"]["b"].where)
            check("b → a at its path", graphs[()]["b"]["a"].where == "src/b.rs:2", graphs[()]["b"]["a"].where)
            v = {a: sorted(e) for a, e in graphs.get(("v",), {}).items()}
            check("v's edges", v == {"x": ["y"], "y": ["x"]}, str(v))
            check("y → x from deep", graphs[("v",)]["y"]["x"].where == "src/v/y/deep.rs:1", graphs[("v",)]["y"]["x"].where)
            check("inline module known", ("quiet", "inner") in fix.modules, str(sorted(fix.modules)))
            out = io.StringIO()
            code = report(crates, out)
            text = out.getvalue()
            check("exit code with loops", code == 1, str(code))
            check("top loop reported", "  loop: fix::a → fix::b → fix::a\n      a → b: src/a.rs:1\n      b → a: src/b.rs:2\n" in text, text)
            check("nested loop reported", "loop: fix::v::x → fix::v::y → fix::v::x" in text, text)
            check("two loops", "2 import loop(s) in 2 group(s)" in text, text)
            check("no loop in the other crate", "other_crate" not in text, text)
            # The command itself fails on a loop, as CI relies on.
            import subprocess

            run = subprocess.run(
                [sys.executable, script, "--root", root], capture_output=True, text=True
            )
            check("command exits 1 on a loop", run.returncode == 1, f"{run.returncode}: {run.stdout}{run.stderr}")
            # With the test module counted, c → a and c → b appear (still no loop through c).
            with_tests = sibling_graphs(workspace_crates(".", with_tests=True)[0])
            check("test imports with --with-tests", sorted(with_tests[()]["c"]) == ["a", "b"], str(with_tests[()].get("c")))
            out = io.StringIO()
            dot(crates, out)
            check("dot edge", '"fix::a" -> "fix::b" [color=red];' in out.getvalue(), out.getvalue())
            check("dot plain edge", '"other_crate::p" -> "other_crate::q";' in out.getvalue(), out.getvalue())
            # Cutting one edge of each loop leaves none.
            with open("src/b.rs", "w", encoding="utf-8") as f:
                f.write("pub struct Thing;\n")
            with open("src/v/y/deep.rs", "w", encoding="utf-8") as f:
                f.write("pub fn h() {}\n")
            out = io.StringIO()
            code = report(workspace_crates(".", with_tests=False), out)
            check("no loops after the cut", code == 0 and "no import loops" in out.getvalue(), out.getvalue())
            # A three-module loop is one cycle, listed once from its smallest module.
            graph = {"r": {"v": Edge("f:1")}, "v": {"t": Edge("f:2")}, "t": {"r": Edge("f:3")}}
            cycles, cut = cycles_in(graph, strongly_connected(graph)[0])
            check("three-cycle once", cycles == [["r", "v", "t"]] and not cut, str(cycles))
        finally:
            os.chdir(cwd)
    for f in failures:
        print(f"self-test FAILED: {f}", file=sys.stderr)
    if not failures:
        print("self-test passed")
    return 1 if failures else 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dot", action="store_true", help="print the module graph as Graphviz DOT")
    parser.add_argument("--all", action="store_true", help="list every loop, not only the shortest of each group")
    parser.add_argument("--with-tests", action="store_true", help="count #[cfg(test)] modules' paths too")
    parser.add_argument("--self-test", action="store_true", help="check this script on fixtures")
    parser.add_argument("--root", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    args = parser.parse_args()
    if args.self_test:
        return self_test()
    os.chdir(os.path.abspath(args.root))
    crates = workspace_crates(".", args.with_tests)
    if args.dot:
        dot(crates, sys.stdout)
        return 0
    return report(crates, sys.stdout, args.all)


if __name__ == "__main__":
    sys.exit(main())
