"""Every module imports as the first module of a fresh interpreter, and the import graph of
``anfc_jax`` has no cycle (not even through an import inside a function)."""
import ast
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCH = os.path.join(ROOT, "benchmarks")
# imports inside functions that may point back up the graph (each with the reason it stays)
ALLOWED_BACK_EDGES = {
    # Preset.validate(): transitional, until tuning/study.py calls schema.validate (issue 18)
    ("anfc_jax.config.spec", "anfc_jax.config.schema"),
}


def _modules(package: str) -> list[str]:
    """Dotted names of the package's modules (``benchmarks`` are scripts: their bare names)."""
    out = []
    for folder, _, files in os.walk(os.path.join(ROOT, package)):
        for f in sorted(files):
            if not f.endswith(".py") or f == "__main__.py":
                continue
            rel = os.path.relpath(os.path.join(folder, f), ROOT)[:-3].replace(os.sep, ".")
            rel = rel[: -len(".__init__")] if rel.endswith(".__init__") else rel
            out.append(rel.split(".", 1)[1] if package == "benchmarks" else rel)
    return sorted(out)


# One parent process that has imported only third-party packages forks one child per module;
# each child imports its module first of all first-party code, then exits. (Preloading jax,
# numpy and matplotlib in the parent keeps each child at tens of milliseconds; the first-party
# graph, where a cycle would live, is fresh in every child.)
FORKER = r"""
import json, os, sys, traceback
sys.path[:0] = [sys.argv[1], sys.argv[2]]
import argparse, tomllib, jax, jax.numpy, numpy, matplotlib, matplotlib.pyplot, optax, scipy.integrate, tomli_w, tqdm  # noqa: E401,F401
failed = {}
for name in json.loads(sys.argv[3]):
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        try:
            import importlib
            importlib.import_module(name)
            os.write(w, b"")
            os._exit(0)
        except BaseException:
            os.write(w, traceback.format_exc()[-1500:].encode())
            os._exit(1)
    os.close(w)
    with os.fdopen(r, "rb") as fh:
        msg = fh.read().decode()
    _, status = os.waitpid(pid, 0)
    if status:
        failed[name] = msg or f"exit status {status}"
print(json.dumps(failed))
"""


@pytest.mark.slow
def test_every_module_imports_first_in_a_fresh_interpreter():
    names = [m for pkg in ("anfc_jax", "tuning", "benchmarks") for m in _modules(pkg)]
    assert "anfc_jax.config.builtins" in names and "common" in names
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", FORKER, ROOT, BENCH, json.dumps(names)], capture_output=True,
                       text=True, timeout=600, env=env, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    failed = json.loads(r.stdout.strip().splitlines()[-1])
    assert not failed, "\n\n".join(f"{k}:\n{v}" for k, v in failed.items())


def _edges() -> dict:
    """{module: {imported first-party module: True when only imported inside a function}}."""
    mods = {m: None for m in _modules("anfc_jax")}
    edges = {}
    for m in mods:
        path = os.path.join(ROOT, *m.split("."))
        is_pkg = os.path.isdir(path)
        tree = ast.parse(open(os.path.join(path, "__init__.py") if is_pkg else path + ".py").read())
        top = {id(n) for n in tree.body}
        here = m.split(".") if is_pkg else m.split(".")[:-1]
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = ".".join(here[: len(here) - node.level + 1] if node.level else [])
                mod = ".".join(x for x in (base, node.module) if x)
                targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in mods else mod for a in node.names]
            else:
                continue
            for t in targets:
                while t not in mods and "." in t:
                    t = t.rsplit(".", 1)[0]
                if t in mods and t != m:
                    lazy = id(node) not in top
                    edges.setdefault(m, {})[t] = edges.get(m, {}).get(t, True) and lazy
    return edges


def test_import_graph_of_anfc_jax_has_no_cycle():
    edges = _edges()
    assert "anfc_jax.config.schema" in edges["anfc_jax.config.presets"]  # the graph is really read
    graph = {m: {t for t in ts if (m, t) not in ALLOWED_BACK_EDGES} for m, ts in edges.items()}
    state, cycles = {}, []

    def visit(m, path):
        state[m] = "open"
        for t in sorted(graph.get(m, ())):
            if state.get(t) == "open":
                cycles.append(path[path.index(t):] + [t])
            elif t not in state:
                visit(t, path + [t])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)
    for a, b in ALLOWED_BACK_EDGES:  # an allowed edge is an import inside a function, never at the top
        assert edges[a][b] is True, (a, b)


def test_fast_compile_flag_is_opt_in_set_once_and_only_where_it_was_measured(monkeypatch):
    """With ANFC_FAST_COMPILE=1, ``import anfc_jax`` adds XLA:CPU's older fusion emitters to
    XLA_FLAGS for the jaxlib versions it was measured on, keeps what XLA_FLAGS already holds, never
    adds it twice and leaves a user's own choice of the emitters alone; without it (the default) or
    on another jaxlib it does nothing."""
    import importlib.metadata

    import anfc_jax

    flag = anfc_jax._FAST_COMPILE_FLAG
    version = tuple(int(v) for v in importlib.metadata.version("jaxlib").split(".")[:2])  # before patching
    cases = [  # (XLA_FLAGS before, ANFC_FAST_COMPILE, jaxlib version, XLA_FLAGS after)
        ("", "1", "0.10.2", flag),
        ("--xla_force_host_platform_device_count=2", "1", "0.10.0",
         "--xla_force_host_platform_device_count=2 " + flag),
        (flag, "1", "0.10.2", flag),
        ("--xla_cpu_use_fusion_emitters=true", "1", "0.10.2", "--xla_cpu_use_fusion_emitters=true"),
        ("", "0", "0.10.2", ""),
        ("", None, "0.10.2", ""),
        ("", "1", "0.9.2", ""),
        ("", "1", "0.11.0", ""),
    ]
    for before, switch, jaxlib, after in cases:
        monkeypatch.setenv("XLA_FLAGS", before)
        if switch is None:
            monkeypatch.delenv("ANFC_FAST_COMPILE", raising=False)
        else:
            monkeypatch.setenv("ANFC_FAST_COMPILE", switch)
        monkeypatch.setattr(importlib.metadata, "version", lambda name, v=jaxlib: v)
        anfc_jax._set_compile_flags()
        assert os.environ["XLA_FLAGS"] == after, (before, switch, jaxlib)
    # and in fresh interpreters, where it acts before the backend starts (this jaxlib: 0.10.x)
    code = "import anfc_jax, os; print(os.environ.get('XLA_FLAGS', ''))"
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "ANFC_FAST_COMPILE")}
    for switch, want in (("1", flag if (0, 10) <= version < (0, 11) else ""), (None, "")):
        e = env if switch is None else dict(env, ANFC_FAST_COMPILE=switch)
        out = subprocess.run([sys.executable, "-c", code], env=e, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        assert out.stdout.strip() == want
