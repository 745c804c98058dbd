"""deploy/: every `factory ...` command in the container image, the Kubernetes manifests, the
Slurm script, the systemd unit, the zenoh configs' comments and deploy/README.md is checked
against the CLI's own argument parser (subcommands and exact flag names, then a full parse),
and the Kubernetes objects against what the coordinator and workers need."""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shlex
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT

from factory.cli import build_parser

DEPLOY = ROOT / "deploy"
K8S = DEPLOY / "k8s"
SBATCH = DEPLOY / "slurm" / "physim-workers.sbatch"
UNIT = DEPLOY / "physim-worker@.service"
CONTAINERFILE = DEPLOY / "Containerfile"


# --------------------------------------------------------------------------- a YAML subset
# PyYAML is not a dependency: this reads the block-style subset the manifests use (mappings,
# sequences, plain/quoted scalars, `|` literal blocks, JSON-style flow collections, comments,
# `---` documents) and refuses anything else, so a manifest it cannot read fails the test.


class YamlError(ValueError):
    pass


_KEY = re.compile(r"""^(?P<key>"[^"]*"|'[^']*'|[^\s#'"\-\[\]{}&*!|>%@`][^#]*?|-[^\s#][^#]*?)\s*:(?:\s+(?P<rest>.*))?$""")


def _strip_comment(s: str) -> str:
    quote = None
    for i, ch in enumerate(s):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'" and (i == 0 or s[i - 1] in " \t[{,:"):
            quote = ch
        elif ch == "#" and (i == 0 or s[i - 1] in " \t"):
            return s[:i].rstrip()
    return s.rstrip()


def _scalar(s: str, where: str) -> Any:
    s = s.strip()
    if s.startswith('"'):
        return json.loads(s)
    if s.startswith("'"):
        if not (len(s) >= 2 and s.endswith("'")):
            raise YamlError(f"{where}: unterminated string {s!r}")
        return s[1:-1].replace("''", "'")
    if s[:1] in "[{":
        try:
            return json.loads(s)
        except json.JSONDecodeError as exc:
            raise YamlError(f"{where}: flow collections must be JSON here: {s!r}") from exc
    if s[:1] in "&*!|>%@`":
        raise YamlError(f"{where}: unsupported YAML {s!r}")
    if s in ("true", "True"):
        return True
    if s in ("false", "False"):
        return False
    if s in ("null", "~", ""):
        return None
    if re.fullmatch(r"0[0-7]+", s):  # YAML 1.1 octal, as Kubernetes reads defaultMode: 0440
        return int(s, 8)
    if re.fullmatch(r"[-+]?(0|[1-9][0-9]*)", s):
        return int(s)
    if re.fullmatch(r"[-+]?([0-9]+\.[0-9]*|\.[0-9]+)([eE][-+]?[0-9]+)?", s):
        return float(s)
    return s


class _Reader:
    def __init__(self, lines: list[str], where: str) -> None:
        self.lines, self.i, self.where = lines, 0, where

    def peek(self) -> tuple[int, str] | None:
        while self.i < len(self.lines):
            raw = self.lines[self.i]
            if "\t" in raw[: len(raw) - len(raw.lstrip())]:
                raise YamlError(f"{self.where}:{self.i + 1}: tab in indentation")
            text = _strip_comment(raw)
            if text.strip():
                return len(text) - len(text.lstrip(" ")), text.strip()
            self.i += 1
        return None

    def err(self, msg: str) -> YamlError:
        return YamlError(f"{self.where}:{self.i + 1}: {msg}")

    def node(self, indent: int) -> Any:
        nxt = self.peek()
        if nxt is None:
            return None
        if nxt[1] == "-" or nxt[1].startswith("- "):
            return self.seq(nxt[0])
        return self.map(nxt[0])

    def seq(self, indent: int) -> list:
        out: list = []
        while (nxt := self.peek()) and nxt[0] == indent and (nxt[1] == "-" or nxt[1].startswith("- ")):
            rest = nxt[1][1:].strip()
            if not rest:
                self.i += 1
                child = self.peek()
                if child is None or child[0] <= indent:
                    out.append(None)
                else:
                    out.append(self.node(child[0]))
            elif _KEY.match(rest):
                # "- key: value": a mapping whose first line is this one, two columns in
                col = indent + (len(nxt[1]) - len(rest))
                self.lines[self.i] = " " * col + rest
                out.append(self.map(col))
            else:
                self.i += 1
                out.append(_scalar(rest, f"{self.where}:{self.i}"))
        nxt = self.peek()
        if nxt and nxt[0] > indent:
            raise self.err("bad indentation after a sequence item")
        return out

    def block(self, indent: int, chomp: str) -> str:
        body: list[str] = []
        while self.i < len(self.lines):
            raw = self.lines[self.i]
            if raw.strip() and len(raw) - len(raw.lstrip(" ")) <= indent:
                break
            body.append(raw)
            self.i += 1
        while body and not body[-1].strip():
            body.pop()
        if not body:
            return ""
        cut = min(len(b) - len(b.lstrip(" ")) for b in body if b.strip())
        text = "\n".join(b[cut:] if b.strip() else "" for b in body)
        return text if chomp == "-" else text + "\n"

    def map(self, indent: int) -> dict:
        out: dict = {}
        while (nxt := self.peek()) and nxt[0] == indent and not (nxt[1] == "-" or nxt[1].startswith("- ")):
            m = _KEY.match(nxt[1])
            if not m:
                raise self.err(f"expected `key: value`, got {nxt[1]!r}")
            key = m["key"].strip()
            key = _scalar(key, self.where) if key[:1] in "\"'" else key
            if key in out:
                raise self.err(f"duplicate key {key!r}")
            rest = (m["rest"] or "").strip()
            self.i += 1
            if rest in ("|", "|-"):
                out[key] = self.block(indent, rest[1:])
            elif rest:
                out[key] = _scalar(rest, f"{self.where}:{self.i}")
            else:
                child = self.peek()
                if child and (child[0] > indent or (child[0] == indent and (child[1] == "-" or child[1].startswith("- ")))):
                    out[key] = self.node(child[0])
                else:
                    out[key] = None
        nxt = self.peek()
        if nxt and nxt[0] > indent:
            raise self.err(f"bad indentation: {nxt[1]!r}")
        return out


def load_yaml_documents(text: str, where: str = "<yaml>") -> list[Any]:
    docs, chunk = [], []
    for line in [*text.splitlines(), "---"]:
        if line.rstrip() == "---":
            r = _Reader(chunk, where)
            if r.peek() is not None:
                doc = r.node(0)
                if r.peek() is not None:
                    raise r.err("content after the document's top level")
                docs.append(doc)
            chunk = []
        else:
            chunk.append(line)
    return docs


def yaml_documents(path: Path) -> list[Any]:
    docs = load_yaml_documents(path.read_text(), str(path.relative_to(ROOT)))
    try:  # where PyYAML exists, the subset reader must agree with it
        import yaml  # type: ignore[import-untyped]
    except ImportError:
        return docs
    assert [d for d in yaml.safe_load_all(path.read_text()) if d is not None] == docs
    return docs


# --------------------------------------------------------------------------- commands


@dataclass
class Command:
    argv: list[str]
    where: str
    full: bool = True  # a complete command line (parsed in full), or a mention in prose (flags only)


_PARSER = build_parser()


def _subparsers() -> dict[str, Any]:
    import argparse

    for action in _PARSER._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    raise AssertionError("factory's parser has no subcommands")


SUBPARSERS = _subparsers()


def _is_factory(token: str) -> bool:
    return token == "factory" or token.endswith("/bin/factory")


def check_command(cmd: Command) -> Any:
    """The subcommand and every flag must exist exactly (no abbreviations), every flag that
    takes a value must have one, and a complete command line must parse. Returns the
    namespace of a full parse (or None)."""
    argv, where = cmd.argv, cmd.where
    assert argv and _is_factory(argv[0]), f"{where}: not a factory command: {argv}"
    args = argv[1:]
    top = _PARSER._option_string_actions
    i = 0
    while i < len(args) and args[i].startswith("-"):  # options before the subcommand
        assert args[i] in top, f"{where}: factory has no top-level option {args[i]!r} ({shlex.join(argv)})"
        i += 1
    if i == len(args):
        assert cmd.full and set(args) & {"-h", "--help"}, f"{where}: no subcommand in {shlex.join(argv)}"
        return None
    sub = args[i]
    assert sub in SUBPARSERS, f"{where}: factory has no subcommand {sub!r} (known: {sorted(SUBPARSERS)}) in {shlex.join(argv)}"
    options = SUBPARSERS[sub]._option_string_actions
    rest = args[i + 1 :]
    j = 0
    while j < len(rest):
        tok = rest[j]
        if tok.startswith("-") and not re.fullmatch(r"-\d+(\.\d+)?", tok) and tok != "-":
            flag, eq, _ = tok.partition("=")
            action = options.get(flag) or top.get(flag)
            assert action is not None, (f"{where}: `factory {sub}` has no option {flag!r} "
                                        f"(known: {sorted(o for o in options if o.startswith('--'))}) in {shlex.join(argv)}")
            if action.nargs == 0:
                assert not eq, f"{where}: {flag} takes no value in {shlex.join(argv)}"
            elif not eq:
                assert j + 1 < len(rest), f"{where}: {flag} needs a value in {shlex.join(argv)}"
                j += 1
        j += 1
    if not cmd.full:
        return None
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            ns = _PARSER.parse_args(args)
    except SystemExit as exc:
        raise AssertionError(f"{where}: `{shlex.join(argv)}` does not parse: {err.getvalue().strip()}") from exc
    return ns


def _expand(text: str, env: dict[str, str] | None = None) -> str:
    """Shell-like variables in an example: ${V:-default} -> default, $V, ${V}, $(V) -> a value."""
    env = env or {}
    text = re.sub(r"\$\{(\w+):-([^}]*)\}", lambda m: env.get(m[1], m[2]), text)
    text = re.sub(r"\$\((\w+)\)", lambda m: env.get(m[1], "value"), text)
    text = re.sub(r"\$\(([^)]*)\)", "1", text)
    return re.sub(r"\$\{?(\w+)\}?", lambda m: env.get(m[1], "1"), text)


_LINE_PREFIX = re.compile(r"^\s*(?:#+|//+|>)?\s*(?:\$\s+)?(?:exec\s+)?")
_IMAGE_RUN = re.compile(r"\b(?:podman|docker)\s+run\b.*?\s(?:\S+/)?physim-factory(?::\S+)?\s+(\S.*)$")
_FACTORY_LINE = re.compile(r"^((?:\S*/)?factory\s+\S.*)$")
_SPAN = re.compile(r"`([^`]+)`")


def _joined(lines: list[str]) -> list[tuple[int, str]]:
    """Lines with backslash continuations joined (a continued comment's markers dropped), each
    with its first line's number."""
    out: list[tuple[int, str]] = []
    buf: str | None = None
    start = 0
    for n, line in enumerate(lines, 1):
        text = line.rstrip()
        more = text.endswith("\\")
        piece = text[:-1] if more else text
        if buf is None:
            start, buf = n, piece
        else:
            buf = f"{buf} {_LINE_PREFIX.sub('', piece)}"
        if not more:
            out.append((start, buf))
            buf = None
    if buf is not None:
        out.append((start, buf))
    return out


def _line_command(text: str, where: str) -> Command | None:
    body = _LINE_PREFIX.sub("", text, count=1).rstrip()
    if m := _IMAGE_RUN.search(body):
        return Command(["factory", *shlex.split(_expand(m[1]))], where)
    if m := _FACTORY_LINE.match(body):
        return Command(shlex.split(_expand(m[1])), where)
    return None


def _span_commands(text: str, where: str) -> list[Command]:
    out = []
    for m in _SPAN.finditer(text):
        words = m[1].split()
        if len(words) >= 2 and _is_factory(words[0]) and re.fullmatch(r"[a-z][a-z0-9-]*", words[1]):
            out.append(Command(shlex.split(_expand(" ".join(words))), where, full=False))
    return out


def text_commands(path: Path) -> list[Command]:
    """Commands written in prose: complete lines (in comments, or in a markdown file's code
    blocks) and `factory ...` mentions in backticks (checked for flags only)."""
    rel = str(path.relative_to(ROOT))
    lines = path.read_text().splitlines()
    out: list[Command] = []
    if path.suffix == ".md":
        prose, fenced, in_code = [], [], False
        for line in lines:
            if re.match(r"^\s*(?:>\s*)?```", line):
                in_code = not in_code
                prose.append("")
                fenced.append("")
                continue
            (fenced if in_code else prose).append(line)
            (prose if in_code else fenced).append("")
        for n, line in _joined(fenced):
            if c := _line_command(line, f"{rel}:{n}"):
                out.append(c)
        text = "\n".join(re.sub(r"^\s*>", "", p) for p in prose)
        out += _span_commands(text, rel)
        return out
    comment = ("//",) if path.suffix == ".json5" else ("#",)
    for n, line in _joined(lines):
        if line.lstrip().startswith(comment) and (c := _line_command(line, f"{rel}:{n}")):
            out.append(c)
        out += _span_commands(line, f"{rel}:{n}")
    return out


def _container_specs(doc: dict) -> list[dict]:
    spec = doc.get("spec", {})
    pod = spec.get("template", {}).get("spec", {}) if doc.get("kind") != "Pod" else spec
    if doc.get("kind") in ("CronJob",):
        pod = spec["jobTemplate"]["spec"]["template"]["spec"]
    return [*pod.get("initContainers", []), *pod.get("containers", [])]


def _k8s_documents() -> list[tuple[Path, dict]]:
    out = []
    for path in sorted(K8S.glob("*.yaml")) + sorted(K8S.glob("*.yml")):
        for doc in yaml_documents(path):
            assert isinstance(doc, dict), f"{path}: a document is not a mapping"
            out.append((path, doc))
    return out


def k8s_commands() -> list[Command]:
    out = []
    for path, doc in _k8s_documents():
        for c in _container_specs(doc):
            argv = [*c.get("command", []), *c.get("args", [])]
            where = f"{path.relative_to(ROOT)}: {doc['kind']}/{doc['metadata']['name']} container {c['name']}"
            assert all(isinstance(a, str) for a in argv), f"{where}: command items must be strings (quote numbers): {argv}"
            if not argv:
                continue
            env = {e["name"]: "pod-0" for e in c.get("env", [])}
            for a in argv:
                for ref in re.findall(r"\$\((\w+)\)", a):
                    assert ref in env, f"{where}: $({ref}) is not an env variable of the container (Kubernetes leaves it as is)"
            out.append(Command([_expand(a, env) for a in argv], where))
    return out


def containerfile_instructions() -> list[tuple[str, str]]:
    out = []
    for _, line in _joined(CONTAINERFILE.read_text().splitlines()):
        if line.strip() and not line.lstrip().startswith("#"):
            word, _, rest = line.strip().partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def containerfile_commands() -> list[Command]:
    ins = dict(containerfile_instructions())  # the last ENTRYPOINT / CMD counts
    entry = json.loads(ins["ENTRYPOINT"])
    cmd = json.loads(ins.get("CMD", "[]"))
    return [Command([*entry, *cmd], "deploy/Containerfile: ENTRYPOINT + CMD")]


def unit_commands() -> list[Command]:
    out = []
    for n, line in enumerate(UNIT.read_text().splitlines(), 1):
        if line.startswith("ExecStart="):
            value = line.partition("=")[2].lstrip("-@:+!")
            out.append(Command(shlex.split(value.replace("%i", "coordinator.example")), f"{UNIT.relative_to(ROOT)}:{n}"))
    return out


def _fake_factory(tmp: Path) -> Path:
    """A `factory` on PATH that prints its arguments as JSON."""
    bin_dir = tmp / "bin"
    bin_dir.mkdir()
    fake = bin_dir / "factory"
    fake.write_text(f"#!{sys.executable}\nimport json, sys\nprint(json.dumps(sys.argv[1:]))\n")
    fake.chmod(0o755)
    return bin_dir


def run_sbatch(tmp: Path, **env: str) -> subprocess.CompletedProcess:
    """The Slurm script as Slurm runs it (bash, the array variables set), `factory` faked."""
    base = {k: v for k, v in os.environ.items() if k in ("LANG", "LC_ALL", "TMPDIR")}
    if not (tmp / "bin").exists():
        _fake_factory(tmp)
    base.update({"PATH": f"{tmp / 'bin'}:/usr/bin:/bin", "HOME": str(tmp / "home"), "SLURM_ARRAY_JOB_ID": "4242",
                 "SLURM_ARRAY_TASK_ID": "7", "SLURM_CPUS_PER_TASK": "2", "SLURM_JOB_ID": "4249"})
    base.update(env)
    return subprocess.run(["bash", str(SBATCH)], env=base, capture_output=True, text=True, timeout=30)


def _secure_home(tmp: Path) -> Path:
    clients = tmp / "home" / "physim" / "secure" / "clients"
    clients.mkdir(parents=True, exist_ok=True)
    (clients / "worker.json5").write_text("{}\n")
    return clients / "worker.json5"


def all_commands(tmp: Path) -> dict[str, list[Command]]:
    _secure_home(tmp)
    proc = run_sbatch(tmp)
    assert proc.returncode == 0, f"{SBATCH}: {proc.stderr}"
    slurm = [Command(["factory", *json.loads(line)], f"{SBATCH.relative_to(ROOT)} (run by bash)")
             for line in proc.stdout.splitlines() if line.startswith("[")]
    by_file: dict[str, list[Command]] = {
        "deploy/Containerfile": containerfile_commands(),
        "deploy/k8s": k8s_commands(),
        "deploy/slurm/physim-workers.sbatch": slurm,
        "deploy/physim-worker@.service": unit_commands(),
    }
    for path in sorted(p for p in DEPLOY.rglob("*") if p.is_file()):
        by_file.setdefault(str(path.relative_to(ROOT)), []).extend(text_commands(path))
    return by_file


# --------------------------------------------------------------------------- the checks


@pytest.fixture(scope="module")
def commands(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[Command]]:
    return all_commands(tmp_path_factory.mktemp("deploy"))


def _flat(commands: dict[str, list[Command]]) -> list[Command]:
    return [c for cs in commands.values() for c in cs]


def _value(argv: list[str], flag: str) -> str | None:
    for k, a in enumerate(argv):
        if a == flag and k + 1 < len(argv):
            return argv[k + 1]
        if a.startswith(flag + "="):
            return a.partition("=")[2]
    return None


def test_every_deployment_file_has_its_commands_found(commands: dict[str, list[Command]]) -> None:
    """The extraction itself: each place that runs the factory yields its command lines (so a
    command the extraction misses cannot pass unchecked)."""
    expected = {
        "deploy/Containerfile": 1,
        "deploy/k8s": 3,
        "deploy/slurm/physim-workers.sbatch": 1,
        "deploy/physim-worker@.service": 1,
        "deploy/coordinator.json5": 3,
        "deploy/worker.json5": 2,
        "deploy/README.md": 6,
    }
    for where, n in expected.items():
        assert len(commands.get(where, [])) >= n, f"{where}: expected at least {n} factory commands, found {commands.get(where)}"
    full = [c for c in _flat(commands) if c.full]
    subs = {c.argv[1] for c in full if len(c.argv) > 1}
    assert {"coordinator", "worker", "certs", "status"} <= subs


def test_every_command_uses_existing_subcommands_and_flags(commands: dict[str, list[Command]]) -> None:
    problems = []
    for c in _flat(commands):
        try:
            check_command(c)
        except AssertionError as exc:
            problems.append(str(exc))
    assert not problems, "\n".join(problems)


def test_commands_are_consistent_with_security_and_job_kinds(commands: dict[str, list[Command]]) -> None:
    """What the CLI checks only at run time: a coordinator reachable from other hosts is
    --secure over TLS (or explicitly --insecure), --secure is not combined with
    --zenoh-config, a TLS worker has a client config, kinds exist, and workers that read the
    store (train, register) log in as a user with the reader role."""
    from factory.queue.security import DEFAULT_USERS, is_loopback
    from factory.queue.worker import BUILTIN_HANDLERS

    for c in _flat(commands):
        if not c.full or len(c.argv) < 2:
            continue
        ns = check_command(c)
        if ns is None:
            continue
        if c.argv[1] == "coordinator":
            listen = ns.listen or []
            exposed = [e for e in listen if not is_loopback(e)]
            if exposed and not ns.insecure:
                assert ns.secure, f"{c.where}: {exposed} without --secure DIR (or --insecure) is refused"
                assert all(e.startswith("tls/") for e in exposed), f"{c.where}: --secure serves TLS endpoints only: {exposed}"
            assert not (ns.secure and ns.zenoh_config), f"{c.where}: --secure makes the zenoh config; no --zenoh-config too"
        if c.argv[1] == "worker":
            kinds = [k for k in ns.kinds.split(",") if k]
            assert kinds and set(kinds) <= set(BUILTIN_HANDLERS), f"{c.where}: unknown kinds {kinds}"
            if any(e.startswith("tls/") for e in ns.connect):
                assert ns.zenoh_config, f"{c.where}: a TLS connection needs the client config (CA, credentials): --zenoh-config"
            user = Path(ns.zenoh_config or "").stem
            if user in DEFAULT_USERS and set(kinds) & {"train", "register"}:
                assert "reader" in DEFAULT_USERS[user], (f"{c.where}: {kinds} read the store; user {user!r} has roles "
                                                         f"{DEFAULT_USERS[user]}, use clients/trainer.json5")
        for a in c.argv:
            if a.startswith("deploy/"):
                assert (ROOT / a).exists(), f"{c.where}: {a} does not exist"


def test_checker_rejects_what_the_cli_does_not_have() -> None:
    """A misspelt or missing flag fails (also where argparse would accept an abbreviation)."""
    ok = Command(["factory", "worker", "--connect", "tls/h:7447", "--exit-when-done", "-n", "1"], "t")
    assert check_command(ok).exit_when_done is True
    for argv in (["factory", "worker", "--connect", "tls/h:7447", "--exit-when-don"],  # an abbreviation argparse accepts
                 ["factory", "worker", "--conect", "tls/h:7447"],
                 ["factory", "worker", "--connect"],
                 ["factory", "worker", "--kinds", "render"],  # --connect is required
                 ["factory", "coordinator", "--keep-serving=yes"],
                 ["factory", "workers", "--connect", "x"],
                 ["factory", "--debug", "status"],
                 ["factory", "train", "--data", "r", "--out", "o", "--arch", "vgg16"]):
        with pytest.raises(AssertionError):
            check_command(Command(argv, "t"))
    with pytest.raises(AssertionError):
        check_command(Command(["factory", "certs", "--hots", "h"], "t", full=False))
    assert check_command(Command(["factory", "certs", "--host", "h"], "t", full=False)) is None


def test_yaml_subset_reader() -> None:
    text = ("a: 1\nb:\n  - x\n  - \"2\"\n  - k: v\n    j: [\"p\", \"q\"]\nc: |\n  line one\n  # kept\n\n  three\n"
            "d: 0440  # octal\ne: {}\n---\n- name: n\n  value: \"a: b\" # c\n")
    assert load_yaml_documents(text) == [
        {"a": 1, "b": ["x", "2", {"k": "v", "j": ["p", "q"]}], "c": "line one\n# kept\n\nthree\n", "d": 0o440, "e": {}},
        [{"name": "n", "value": "a: b"}],
    ]
    for bad in ("a: 1\n  b: 2\n", "a: 1\na: 2\n", "a: &x 1\n", "a: [b, c]\n"):
        with pytest.raises(YamlError):
            load_yaml_documents(bad)


# ----- Kubernetes


def _objects() -> dict[tuple[str, str], dict]:
    out: dict[tuple[str, str], dict] = {}
    for path, doc in _k8s_documents():
        if doc.get("kind") == "Kustomization":
            continue
        for field in ("apiVersion", "kind", "metadata"):
            assert field in doc, f"{path}: a document without {field}"
        assert "namespace" not in doc["metadata"], f"{path}: {doc['kind']}/{doc['metadata']['name']} names a namespace"
        key = (doc["kind"], doc["metadata"]["name"])
        assert key not in out, f"{path}: {key} twice"
        out[key] = doc
    return out


def _pod(doc: dict) -> dict:
    return doc["spec"]["template"]["spec"]


def _mounts(container: dict, pod: dict) -> dict[str, tuple[dict, dict]]:
    """mountPath -> (volumeMount, volume or volumeClaimTemplate)."""
    volumes = {v["name"]: v for v in pod.get("volumes", [])}
    out = {}
    for m in container.get("volumeMounts", []):
        assert m["name"] in volumes or m["name"] in pod.get("_claims", {}), f"volumeMount {m['name']} has no volume"
        out[m["mountPath"]] = (m, volumes.get(m["name"]) or pod["_claims"][m["name"]])
    return out


def _workload(objects: dict, kind: str, name: str) -> tuple[dict, dict, dict]:
    assert (kind, name) in objects, f"deploy/k8s has no {kind}/{name} (has {sorted(objects)})"
    doc = objects[(kind, name)]
    spec = doc["spec"]
    labels = spec["template"]["metadata"]["labels"]
    assert spec["selector"]["matchLabels"].items() <= labels.items(), f"{kind}/{name}: the selector does not match the pod labels"
    pod = dict(_pod(doc))
    pod["_claims"] = {t["metadata"]["name"]: t for t in spec.get("volumeClaimTemplates", [])}
    (container,) = pod["containers"]
    assert container.get("image"), f"{kind}/{name}: no image"
    return doc, pod, container


def _secret_file(mounts: dict, path: str) -> tuple[str, str]:
    """The Secret and key that a file path inside a mounted Secret comes from."""
    folder, _, name = path.rpartition("/")
    assert folder in mounts, f"{path}: no volume mounted at {folder} (mounts: {sorted(mounts)})"
    m, vol = mounts[folder]
    assert "secret" in vol, f"{folder} is not a Secret volume"
    items = vol["secret"].get("items")
    if items is not None:
        keys = {i["path"]: i["key"] for i in items}
        assert name in keys, f"{path}: Secret {vol['secret']['secretName']} mounted at {folder} has no item {name}"
        return vol["secret"]["secretName"], keys[name]
    return vol["secret"]["secretName"], name


def test_k8s_coordinator_statefulset() -> None:
    objects = _objects()
    doc, pod, c = _workload(objects, "StatefulSet", "physim-coordinator")
    assert doc["spec"]["replicas"] == 1
    argv = c["command"] + c.get("args", [])
    assert argv[:2] == ["factory", "coordinator"] and "--keep-serving" in argv
    mounts = _mounts(c, pod)
    # the runs on a persistent volume claim
    out = _value(argv, "--out")
    assert out == "/data/runs" and out in mounts, f"--out {out}: mounts {sorted(mounts)}"
    runs_mount, runs = mounts[out]
    assert runs_mount["name"] in pod["_claims"] or "persistentVolumeClaim" in runs, "/data/runs is not a persistent volume"
    if runs_mount["name"] in pod["_claims"]:
        assert runs["spec"]["resources"]["requests"]["storage"]
    assert not runs_mount.get("readOnly")
    # the `factory certs` folder, from a Secret, read-only
    secure = _value(argv, "--secure")
    assert secure == "/etc/physim/secure" and secure in mounts
    m, vol = mounts[secure]
    assert m.get("readOnly") is True and "secret" in vol and vol["secret"]["secretName"]
    items = vol["secret"].get("items")
    if items is not None:  # everything --secure reads (factory/queue/security.py router_config)
        assert {"ca.crt", "router.crt", "router.key", "users.txt", "roles.json", "coordinator-credentials.json"} <= {
            i["path"] for i in items}
        assert "ca.key" not in {i["path"] for i in items}
    # the configuration from a ConfigMap, and it loads
    config = _value(argv, "--config")
    folder, _, name = config.rpartition("/")
    assert folder in mounts and "configMap" in mounts[folder][1], f"--config {config} is not from a ConfigMap"
    cm = objects[("ConfigMap", mounts[folder][1]["configMap"]["name"])]
    assert name in cm["data"], f"ConfigMap {cm['metadata']['name']} has no {name}"
    tomllib.loads(cm["data"][name])
    # TLS on 7447, exposed by the Service the workers connect to
    listen = _value(argv, "--listen")
    assert listen == "tls/0.0.0.0:7447"
    assert any(p["containerPort"] == 7447 for p in c["ports"])
    svc = objects[("Service", doc["spec"]["serviceName"])]
    assert svc["spec"]["selector"].items() <= doc["spec"]["template"]["metadata"]["labels"].items()
    assert any(p["port"] == 7447 for p in svc["spec"]["ports"])


def test_k8s_configmap_scene_configuration_is_valid(tmp_path: Path) -> None:
    from factory.scene.load import load_config

    cm = _objects()[("ConfigMap", "physim-config")]
    (tmp_path / "run.toml").write_text(cm["data"]["run.toml"])
    cfg = load_config(tmp_path / "run.toml")
    assert cfg.num_scenes > 0


def _check_worker(objects: dict, name: str, kinds: set[str]) -> tuple[dict, dict, list[str]]:
    doc, pod, c = _workload(objects, "Deployment", name)
    assert isinstance(doc["spec"].get("replicas"), int) and doc["spec"]["replicas"] >= 1, f"{name}: replicas"
    argv = c["command"] + c.get("args", [])
    assert argv[:2] == ["factory", "worker"]
    assert set(_value(argv, "--kinds").split(",")) == kinds
    # connects to the coordinator's Service over TLS
    connect = _value(argv, "--connect")
    scheme, _, hostport = connect.partition("/")
    host, _, port = hostport.rpartition(":")
    assert scheme == "tls" and ("Service", host) in objects and port == "7447", connect
    # the client config from a Secret, and the CA where the client config names it
    mounts = _mounts(c, pod)
    secret, key = _secret_file(mounts, _value(argv, "--zenoh-config"))
    ca_secret, _ = _secret_file(mounts, "/etc/physim/secure/ca.crt")
    assert ca_secret == secret, f"{name}: the client config and ca.crt come from different Secrets"
    for m, _vol in mounts.values():
        if m["mountPath"].startswith("/etc/physim"):
            assert m.get("readOnly") is True
    return doc, c, argv


def test_k8s_cpu_workers() -> None:
    objects = _objects()
    _, c, argv = _check_worker(objects, "physim-worker", {"simulate", "render"})
    assert _value(argv, "--zenoh-config") == "/etc/physim/client/worker.json5"
    assert _value(argv, "-n") == "1"
    assert "nvidia.com/gpu" not in json.dumps(c.get("resources", {}))


def test_k8s_gpu_workers() -> None:
    objects = _objects()
    _, c, argv = _check_worker(objects, "physim-gpu-worker", {"render", "train"})
    res = c["resources"]
    assert res.get("limits", {}).get("nvidia.com/gpu") == 1, "GPUs are requested in limits"
    assert res.get("requests", {}).get("nvidia.com/gpu", 1) == 1
    env = {e["name"]: e.get("value", "") for e in c.get("env", [])}
    assert "graphics" in env.get("NVIDIA_DRIVER_CAPABILITIES", ""), "EGL on the GPU needs the graphics driver capability"


def test_kustomization_lists_every_manifest() -> None:
    (kust,) = yaml_documents(K8S / "kustomization.yaml")
    manifests = {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml"}
    assert set(kust["resources"]) == manifests


# ----- container image, Slurm, zenoh configs


def test_containerfile() -> None:
    ins = containerfile_instructions()
    words = [w for w, _ in ins]
    assert words[0] == "FROM" and ins[0][1].startswith("python:3.11-slim")
    run = " ".join(rest for w, rest in ins if w == "RUN")
    for pkg in ("libusb-1.0-0", "libegl1", "libgl1"):
        assert re.search(rf"apt-get install[^&]*\s{re.escape(pkg)}(\s|$)", run), f"the image does not apt-get install {pkg}"
    assert "pip install '.[ml]'" in run
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "ml" in pyproject["project"]["optional-dependencies"]
    entry = json.loads(dict(ins)["ENTRYPOINT"])
    assert entry == ["factory"] and pyproject["project"]["scripts"]["factory"] == "factory.cli:main"
    # what it copies exists, and it copies every package pip installs
    copied = set()
    for w, rest in ins:
        if w == "COPY":
            *srcs, _dst = [a for a in rest.split() if not a.startswith("--")]
            for s in srcs:
                assert (ROOT / s).exists(), f"deploy/Containerfile copies {s}, which is not in the repository"
                copied.add(s.rstrip("/"))
    if "." not in copied:
        for pattern in pyproject["tool"]["setuptools"]["packages"]["find"]["include"]:
            top = pattern.rstrip("*").rstrip(".")
            assert top in copied, f"deploy/Containerfile does not copy the package {top}"
        assert "pyproject.toml" in copied


def test_slurm_script(tmp_path: Path) -> None:
    text = SBATCH.read_text()
    directives = dict(re.findall(r"^#SBATCH\s+(--[\w-]+)(?:[= ](\S+))?", text, re.M))
    assert directives.get("--array") == "0-15"
    assert int(directives["--cpus-per-task"]) >= 1
    config = _secure_home(tmp_path)
    # the defaults
    proc = run_sbatch(tmp_path)
    assert proc.returncode == 0, proc.stderr
    (line,) = [x for x in proc.stdout.splitlines() if x.startswith("[")]
    argv = ["factory", *json.loads(line)]
    ns = check_command(Command(argv, str(SBATCH)))
    assert argv[1] == "worker" and ns.exit_when_done and ns.n == 1
    assert ns.id == "physim-4242-7"
    assert ns.zenoh_config == str(config)
    assert ns.connect and ns.connect[0].startswith("tls/")
    # COORDINATOR and SECURE_DIR from the environment
    other = tmp_path / "other"
    (other / "clients").mkdir(parents=True)
    (other / "clients" / "worker.json5").write_text("{}\n")
    proc = run_sbatch(tmp_path, COORDINATOR="tls/10.0.0.5:7447", SECURE_DIR=str(other))
    assert proc.returncode == 0, proc.stderr
    ns = check_command(Command(["factory", *json.loads(proc.stdout.splitlines()[-1])], str(SBATCH)))
    assert ns.connect == ["tls/10.0.0.5:7447"] and ns.zenoh_config == str(other / "clients" / "worker.json5")
    # no client config: a clear error, no worker
    proc = run_sbatch(tmp_path, SECURE_DIR=str(tmp_path / "missing"))
    assert proc.returncode == 2 and "no client config" in proc.stderr and not proc.stdout.strip()


@pytest.mark.parametrize("name", ["coordinator.json5", "worker.json5", "tls-router.json5"])
def test_zenoh_configs_are_valid(name: str) -> None:
    import zenoh

    conf = zenoh.Config.from_file(str(DEPLOY / name))  # zenoh refuses unknown fields
    mode = json.loads(conf.get_json("mode"))
    assert mode == ("client" if name == "worker.json5" else "router")


@pytest.mark.parametrize("name", ["coordinator.json5", "worker.json5"])
def test_zenoh_config_comments_mention_secure(name: str) -> None:
    text = (DEPLOY / name).read_text()
    assert "--secure" in text and "factory certs" in text and "--insecure" in text
