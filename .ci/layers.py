#!/usr/bin/env python3
"""Checks the layer rules of docs/ARCHITECTURE.md from the source text:

1. Crates: each workspace crate may depend only on crates below it in LAYERS (its
   Cargo.toml [dependencies] and every `gpcd_*::` / `replay_data_gen::` path in its sources).
2. Binary-only crates: clap and anyhow appear in no library source (the `gpcd` binary's
   src/main.rs and src/cli/, and replay-data-gen's, are the only places).
3. Files: no import circle between the files of a crate. An edge A -> B is a path in A
   (`crate::…`, `super::…`, `self::…`, or a `use` of a sibling module) that names an item
   of file B; `mod` declarations and a parent's `pub use child::…` re-exports do not count
   (the parent owns the child; a re-export names it, it does not use it).

Exit code 1 with the offending edges or cycles; prints a summary otherwise."""
import os, re, sys, collections

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Lowest first. A crate may use any crate listed before it (not only the one right below).
LAYERS = ["gpcd-core", "replay-data-gen", "gpcd-denoise", "gpcd-model", "gpcd-train",
          "gpcd-las", "gpcd-daemon", "gpcd-bench", "gpcd"]
CRATE_DIRS = {"gpcd": "src", "replay-data-gen": "replay-data-gen/src"}
for c in LAYERS:
    CRATE_DIRS.setdefault(c, f"crates/{c}/src")
# Same-level crates that must not see each other.
RANK = {c: i for i, c in enumerate(LAYERS)}
SIBLINGS = [{"gpcd-train", "gpcd-las", "gpcd-daemon"}]

def strip_comments(src):
    src = re.sub(r'//[^\n]*', '', src)
    src = re.sub(r'/\*.*?\*/', '', src, flags=re.S)
    src = re.sub(r'"(?:\\.|[^"\\])*"', '""', src)
    return src

def files_of(crate):
    base = os.path.join(ROOT, CRATE_DIRS[crate])
    out = {}
    for dp, _, fns in os.walk(base):
        for f in fns:
            if not f.endswith('.rs'):
                continue
            p = os.path.join(dp, f)
            rel = os.path.relpath(p, base)[:-3].split(os.sep)
            if rel == ["main"]:
                rel = ["<main>"]  # the binary target: its own root beside lib.rs
            elif rel[-1] in ("mod", "lib"):
                rel = rel[:-1]
            out[tuple(rel)] = p
    return out

errors = []

# 1. crate dependencies
def cargo_deps(crate):
    d = os.path.join(ROOT, os.path.dirname(CRATE_DIRS[crate]), "Cargo.toml")
    text = open(d).read()
    m = re.search(r'^\[dependencies\]\n(.*?)(?=^\[|\Z)', text, re.S | re.M)
    deps = set()
    for line in (m.group(1) if m else "").splitlines():
        name = line.split('=')[0].split('.')[0].strip()
        if name in RANK:
            deps.add(name)
    return deps

for crate in LAYERS:
    for dep in cargo_deps(crate):
        if RANK[dep] >= RANK[crate] or any({crate, dep} <= s for s in SIBLINGS):
            errors.append(f"crate {crate} depends on {dep} (not below it)")
    for mod, path in files_of(crate).items():
        for m in re.finditer(r'\b(gpcd_\w+|replay_data_gen)::', strip_comments(open(path).read())):
            dep = m.group(1).replace('_', '-')
            if dep in RANK and dep != crate and (RANK[dep] >= RANK[crate] or any({crate, dep} <= s for s in SIBLINGS)):
                errors.append(f"{os.path.relpath(path, ROOT)} uses {dep} (not below {crate})")

# binary-only crates stay out of library code
for crate in LAYERS:
    for mod, path in files_of(crate).items():
        if crate in ("gpcd", "replay-data-gen") and mod[:1] in (("<main>",), ("cli",)):
            continue
        for m in re.finditer(r'\b(clap|anyhow)::', strip_comments(open(path).read())):
            errors.append(f"{os.path.relpath(path, ROOT)} uses {m.group(1)} (binaries only)")
            break

# 2. file-level cycles inside each crate
def resolve(mods, segs):
    """Longest module prefix of segs that is a file; None if none beyond the root."""
    for k in range(len(segs), 0, -1):
        if tuple(segs[:k]) in mods:
            return tuple(segs[:k])
    return None

cycles_found = 0
edge_total = 0
for crate in LAYERS:
    mods = files_of(crate)
    graph = collections.defaultdict(set)
    for mod, path in mods.items():
        src = strip_comments(open(path).read())
        # drop the parent's re-exports of its own children: `pub use child::…;`
        children = {m[-1] for m in mods if len(m) == len(mod) + 1 and m[:len(mod)] == mod}
        def is_child_reexport(stmt):
            m = re.match(r'\s*pub(?:\([^)]*\))?\s+use\s+(?:self::)?(\w+)', stmt)
            return bool(m and m.group(1) in children)
        stmts = [s for s in re.findall(r'(?:pub(?:\([^)]*\))?\s+)?use\s+[^;]+;', src) if not is_child_reexport(s)]
        body = re.sub(r'(?:pub(?:\([^)]*\))?\s+)?use\s+[^;]+;', ' ', src)
        paths = []
        for s in stmts:
            s = re.sub(r'^\s*(?:pub(?:\([^)]*\))?\s+)?use\s+', '', s).rstrip(';')
            # expand one level of braces: a::{b, c::d} -> a::b, a::c::d
            m = re.match(r'(.*?)::\{(.*)\}$', s.strip(), re.S)
            if m:
                for part in re.split(r',(?![^{]*\})', m.group(2)):
                    part = part.strip()
                    if part and part != 'self':
                        paths.append(m.group(1) + '::' + re.sub(r'\{.*', '', part).strip(':'))
                    elif part == 'self':
                        paths.append(m.group(1))
            else:
                paths.append(s.strip())
        paths += re.findall(r'\b(?:crate|super|self)(?:::\w+)+', body)
        for p in paths:
            p = re.sub(r'\s+as\s+\w+\s*$', '', p.strip())
            segs = [x.strip() for x in re.split(r'::', p) if x.strip()]
            if not segs:
                continue
            if segs[0] == 'crate':
                segs = segs[1:]
            elif segs[0] in ('super', 'self'):
                base = list(mod)
                while segs and segs[0] in ('super', 'self'):
                    if segs[0] == 'super':
                        base = base[:-1]
                    segs = segs[1:]
                segs = base + segs
            else:
                continue
            target = resolve(mods, segs)
            if target is None or target == mod:
                continue
            # a path to an ancestor module that only passes through it to a child is an edge
            # to the child (resolve takes the longest file prefix already)
            graph[mod].add(target)
    edge_total += sum(len(v) for v in graph.values())
    # Tarjan SCC
    index, low, stack, on, sccs = {}, {}, [], set(), []
    counter = [0]
    sys.setrecursionlimit(10000)
    def strong(v):
        index[v] = low[v] = counter[0]; counter[0] += 1
        stack.append(v); on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                strong(w); low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop(); on.discard(w); comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                sccs.append(comp)
    for v in list(mods):
        if v not in index:
            strong(v)
    for comp in sccs:
        cycles_found += 1
        names = sorted("::".join(c) or "lib" for c in comp)
        errors.append(f"{crate}: import circle between {', '.join(names)}")

if errors:
    print("\n".join(errors))
    sys.exit(1)
print(f"layers ok: {len(LAYERS)} crates, each using only crates below it; "
      f"{edge_total} file-to-file import edges, no circles")
