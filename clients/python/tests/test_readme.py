"""clients/python/README.md runs as written: every fenced block, in order.

The harness:

* **Sections.** A ``## `` heading starts a section (the text before the
  first heading is one too). Blocks run in README order, section by
  section, all in one scratch directory that mirrors the repository root
  (a symlink ``clients`` to the repository's ``clients/``), so that
  ``runs/`` output stays out of the checkout and later sections see what
  earlier ones wrote (``ccqd serve runs/pendulum``).
* **Blocks.** ```` ```sh ```` blocks run with ``bash -euo pipefail`` in the
  scratch directory, with ``$CCQD_BIN_DIR`` (the Rust binaries: ``ccqd``,
  ``ccqd-envserver``) and then this interpreter's directory (its
  ``python``, ``pip``) first on ``PATH``. ```` ```python ```` blocks of one
  section run one after another in one Python interpreter (a user pasting
  them into one session), which ends with the section. Any other fence
  language fails the test. Every block must succeed within
  ``BLOCK_TIMEOUT`` seconds.
* **Markers** (an HTML comment on the line just before a block):
  ``<!-- readme-test: background -->`` starts the block (sh, or python as a
  script of its own) in the background, as a server a user leaves running
  in another terminal; the harness waits until a ccqd liveliness token
  (``ccqd/alive/**``) is reachable at the block's endpoint, and stops the
  process (its process group) when the section ends; it must still be
  running then. ``<!-- readme-test: setup -->`` marks a block of one-time
  setup of the reader's machine that the test's own environment stands in
  for, and so does not run: making and activating the virtualenv, or
  installing the package from a release wheel instead of the clone. Only
  the preamble (before the first section) may hold setup blocks, so no
  section's story is left unrun; the test checks that it runs in a
  virtualenv with its interpreter's ``python`` and ``pip`` first on
  ``PATH``, which is what the setup blocks make. ``<!-- readme-test: output FILE -->`` ... ``<!--
  readme-test: end output -->`` encloses text pasted from FILE (written by
  an earlier block of the section): the README's text must equal the file,
  except the cells of table columns named ``wall s`` (timings). Set
  ``CCQD_README_NUMBERS=structure`` to compare only the lines outside
  tables, the header rows and the cells that are not numbers (for a
  build whose float kernels give other numbers: one built with
  ``--features ccqd-optimizer/avx512`` on an AVX-512 machine, or a machine
  without AVX2 and FMA; a trained network's run follows its kernels).
* **Ports.** Every section's servers listen on ports of their own
  (``tcp/127.0.0.1:PORT``, each background block naming its endpoint
  explicitly), so that a reader who leaves every server running meets no
  "address in use"; the test checks that no two background blocks share a
  port. The harness replaces every loopback port a block names
  (``127.0.0.1:PORT``) with a free loopback port, fresh per section, so
  that the test never meets another process on the README's ports.
* **Install.** The install block from the clone runs as written, in this
  interpreter's virtualenv (``pip install -e`` of the already installed
  package takes seconds); outside a virtualenv the test fails rather than
  install into the system's Python.
"""

import json
import os
import re
import select
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from conftest import BIN, REPO, binary, free_port

README = REPO / "clients" / "python" / "README.md"
BLOCK_TIMEOUT = 300.0  # seconds, any one block
READY_TIMEOUT = 60.0  # seconds for a background server to come up
LANGS = ("sh", "python")
MARKER = re.compile(r"^<!--\s*readme-test:\s*(.*?)\s*-->\s*$")
BLOCK_MARKERS = ("background", "setup")  # markers that qualify the block right after them
LOOPBACK_PORT = re.compile(r"127\.0\.0\.1:(\d+)\b")


class Block:
    def __init__(self, lang, code, line, background, setup=False):
        self.lang, self.code, self.line, self.background, self.setup = lang, code, line, background, setup

    def where(self):
        return f"README.md:{self.line} ({self.lang} block)"


class Output:
    def __init__(self, path, text, line):
        self.path, self.text, self.line = path, text, line


def parse(text):
    """``[(heading, [Block | Output, ...]), ...]`` in README order; malformed
    markers and fences are errors, never skipped."""
    sections = [("(preamble)", [])]
    lines = text.splitlines()
    i, pending = 0, None  # pending: the marker on the line before a block
    while i < len(lines):
        line = lines[i]
        m = MARKER.match(line)
        if line.startswith("## "):
            sections.append((line[3:].strip(), []))
        elif line.startswith("```"):
            lang = line[3:].strip()
            if lang not in LANGS:
                raise ValueError(f"README.md:{i + 1}: fence language {lang!r} (the test runs {', '.join(LANGS)})")
            start = i
            i += 1
            body = []
            while i < len(lines) and lines[i] != "```":
                body.append(lines[i])
                i += 1
            if i == len(lines):
                raise ValueError(f"README.md:{start + 1}: unclosed fence")
            if pending not in (None,) + BLOCK_MARKERS:
                raise ValueError(f"README.md:{start}: marker {pending!r} before a block (only {', '.join(BLOCK_MARKERS)})")
            if pending == "setup" and (len(sections) > 1 or lang != "sh"):
                raise ValueError(
                    f"README.md:{start}: a setup block is sh, in the preamble (one-time setup the test stands in for); "
                    "a section's blocks all run"
                )
            sections[-1][1].append(
                Block(lang, "\n".join(body) + "\n", start + 2, pending == "background", pending == "setup")
            )
            pending = None
        elif m:
            what = m.group(1)
            if what in BLOCK_MARKERS:
                pending = what
            elif what.startswith("output "):
                path, start = what[len("output "):].strip(), i
                i += 1
                body = []
                while i < len(lines) and not (MARKER.match(lines[i]) and MARKER.match(lines[i]).group(1) == "end output"):
                    body.append(lines[i])
                    i += 1
                if i == len(lines):
                    raise ValueError(f"README.md:{start + 1}: output without <!-- readme-test: end output -->")
                sections[-1][1].append(Output(path, "\n".join(body).strip() + "\n", start + 1))
            else:
                raise ValueError(f"README.md:{i + 1}: unknown marker {what!r}")
        elif pending is not None and line.strip():
            raise ValueError(f"README.md:{i}: a {pending} marker must be right before its block")
        i += 1
    return [s for s in sections if s[1]]


# -- Python blocks: one interpreter per section ----------------------------------

DRIVER = textwrap.dedent(
    """
    import json, os, sys, traceback
    results = os.fdopen(int(sys.argv[1]), "w")
    namespace = {"__name__": "__main__"}
    for request in sys.stdin:
        block = json.loads(request)
        try:
            # Padded so that tracebacks give README line numbers.
            exec(compile("\\n" * (block["line"] - 1) + block["code"], "README.md", "exec"), namespace)
            results.write(json.dumps({"ok": True}) + "\\n")
        except BaseException:
            results.write(json.dumps({"ok": False, "error": traceback.format_exc()}) + "\\n")
        results.flush()
    """
)


class Interpreter:
    def __init__(self, workdir, env, log):
        self.log = log
        r, w = os.pipe()
        self.results = os.fdopen(r)
        self.p = subprocess.Popen(
            [sys.executable, "-u", "-c", DRIVER, str(w)], cwd=workdir, env=env, stdin=subprocess.PIPE,
            stdout=log, stderr=subprocess.STDOUT, text=True, pass_fds=(w,), start_new_session=True,
        )
        os.close(w)

    def run(self, block, log_path):
        self.p.stdin.write(json.dumps({"code": block.code, "line": block.line}) + "\n")
        self.p.stdin.flush()
        ready, _, _ = select.select([self.results], [], [], BLOCK_TIMEOUT)
        if not ready:
            self.stop()
            pytest.fail(f"{block.where()} did not finish within {BLOCK_TIMEOUT} s:\n{tail(log_path)}")
        line = self.results.readline()
        if not line:
            pytest.fail(f"{block.where()}: the interpreter died:\n{tail(log_path)}")
        r = json.loads(line)
        if not r["ok"]:
            pytest.fail(f"{block.where()} failed:\n{r['error']}\noutput:\n{tail(log_path)}")

    def stop(self):
        if self.p.poll() is None:
            self.p.stdin.close()
            try:
                self.p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(self.p.pid, signal.SIGKILL)
                self.p.wait(timeout=10)
        self.results.close()


# -- background servers -------------------------------------------------------------


def tail(path, n=60):
    lines = Path(path).read_text(errors="replace").splitlines()
    return "\n".join(lines[-n:])


def wait_ready(block, proc, endpoint, log_path):
    """Until a ccqd liveliness token is reachable at ``endpoint`` (bounded)."""
    from ccqd_client import open_session

    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    deadline = time.monotonic() + READY_TIMEOUT
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"{block.where()} exited ({proc.returncode}) instead of serving:\n{tail(log_path)}")
        try:
            socket.create_connection((host, int(port)), timeout=1).close()
            break
        except OSError:
            time.sleep(0.2)
    else:
        pytest.fail(f"{block.where()}: nothing listens on {endpoint} after {READY_TIMEOUT} s:\n{tail(log_path)}")
    session = open_session(connect=[endpoint])
    try:
        while time.monotonic() < deadline:
            if list(session.liveliness().get("ccqd/alive/**", timeout=1.0)):
                return
            if proc.poll() is not None:
                pytest.fail(f"{block.where()} exited ({proc.returncode}):\n{tail(log_path)}")
            time.sleep(0.2)
    finally:
        session.close()
    pytest.fail(f"{block.where()}: no ccqd server alive at {endpoint} after {READY_TIMEOUT} s:\n{tail(log_path)}")


def stop_group(proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


# -- pasted output ----------------------------------------------------------------------


#: A table cell that holds a number (a value, a median with its quartiles,
#: a count like 1/1), as opposed to a name.
NUMBER = re.compile(r"^[-+]?\d")


def comparable(text, strict):
    """Lines of pasted output as compared: ``wall s`` cells blanked; with
    ``strict`` False, numbers blanked too (non-table lines, headers and
    names remain)."""
    out, timing = [], None
    for line in text.strip().splitlines():
        if not line.startswith("|"):
            out.append(line.rstrip())
            timing = None
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if timing is None:  # a table's header row
            timing = {k for k, c in enumerate(cells) if c == "wall s"}
            out.append(" | ".join(cells))
            continue
        cells = ["" if k in timing or (not strict and NUMBER.match(c)) else c for k, c in enumerate(cells)]
        out.append(" | ".join(cells))
    return out


# -- the test -------------------------------------------------------------------------------


def test_the_readme_parses_into_runnable_sections():
    sections = parse(README.read_text())
    names = [name for name, _ in sections]
    assert names[0] == "(preamble)" and "Your own simulator in ten lines" in names
    blocks = [b for _, items in sections for b in items if isinstance(b, Block)]
    assert {b.lang for b in blocks} == {"sh", "python"} and sum(b.background for b in blocks) >= 3
    # The venv and the wheel install are set up, not run; everything else runs.
    setup = [b for b in blocks if b.setup]
    assert any("-m venv" in b.code for b in setup) and any(".whl" in b.code for b in setup)
    assert any("pip install -e" in b.code for b in blocks if not b.setup), "the install from the clone runs"
    # Every server left running has a port of its own: reading top to bottom
    # with every server still up meets no "address in use".
    servers = {}
    for b in blocks:
        if b.background:
            ports = LOOPBACK_PORT.findall(b.code)
            assert ports, f"{b.where()}: a background block names its endpoint (tcp/127.0.0.1:PORT)"
            assert ports[0] not in servers, f"{b.where()} listens on {ports[0]}, as {servers.get(ports[0])} does"
            servers[ports[0]] = b.where()
    with pytest.raises(ValueError, match="fence language 'pyhton'"):
        parse("## x\n```pyhton\nprint(1)\n```\n")
    with pytest.raises(ValueError, match="unknown marker 'backgroud'"):
        parse("## x\n<!-- readme-test: backgroud -->\n```sh\ntrue\n```\n")
    with pytest.raises(ValueError, match="right before its block"):
        parse("## x\n<!-- readme-test: background -->\ntext\n```sh\ntrue\n```\n")
    with pytest.raises(ValueError, match="a setup block is sh, in the preamble"):
        parse("intro\n## x\n<!-- readme-test: setup -->\n```sh\ntrue\n```\n")
    with pytest.raises(ValueError, match="a setup block is sh, in the preamble"):
        parse("intro\n<!-- readme-test: setup -->\n```python\nprint(1)\n```\n")
    pre = parse("intro\n<!-- readme-test: setup -->\n```sh\npython3 -m venv .venv\n```\n```sh\ntrue\n```\n")
    assert [(b.setup, b.code) for b in pre[0][1]] == [(True, "python3 -m venv .venv\n"), (False, "true\n")]


def test_pasted_output_is_compared_except_timings():
    a = "Budget 5.\n\n| task | QD | wall s |\n|---|---|---|\n| p | 12 | 18 |\n"
    assert comparable(a, True) == comparable(a.replace("| 18 |", "| 19 |"), True)
    assert comparable(a, True) != comparable(a.replace("| 12 |", "| 13 |"), True)
    assert comparable(a, True) != comparable(a.replace("Budget 5", "Budget 6"), True)
    b = "| task | algo | runs | QD | wall s |\n|---|---|---|---|---|\n| p | me | 1 | 12 | 18 |\n"
    assert comparable(b, False) == comparable(b.replace("| 12 |", "| 13 |"), False)
    assert comparable(b, False) != comparable(b.replace("| me |", "| pga-me |"), False)
    # A number anywhere in a row (a target QD-score beside the task) is a number.
    c = "| task | target | algo |\n|---|---|---|\n| p | 172501 | me |\n| p | -3.5 [-5.0, 2.0] | me |\n"
    assert comparable(c, False) == comparable(c.replace("172501", "175543").replace("-3.5", "2.0"), False)
    assert comparable(c, False) != comparable(c.replace("| me |", "| ccqd |"), False)


def test_every_readme_block_runs_as_written(tmp_path):
    if sys.prefix == sys.base_prefix:
        pytest.fail("the README test runs its pip block in a virtualenv; run it with scripts/python-tests.sh")
    for tool in ("ccqd", "ccqd-envserver"):
        binary(tool)
    work = tmp_path / "repo"
    work.mkdir()
    (work / "clients").symlink_to(REPO / "clients")
    env = dict(
        os.environ,
        PATH=os.pathsep.join([str(BIN), str(Path(sys.executable).parent), os.environ.get("PATH", "")]),
        RUST_LOG="warn",
        CCQD_CACHE=str(Path(os.environ.get("TMPDIR", "/tmp")) / "ccqd-test-cache"),
        PYTHONUNBUFFERED="1",
    )
    strict = os.environ.get("CCQD_README_NUMBERS", "exact") != "structure"
    logs = tmp_path / "logs"
    logs.mkdir()
    # What the setup blocks make, the test runs in: this virtualenv's python and pip first.
    for tool in ("python", "pip"):
        found = shutil.which(tool, path=env["PATH"])
        assert found and Path(found).parent == Path(sys.executable).parent, f"{tool} on PATH is {found}, not this venv's"
    for s, (name, items) in enumerate(parse(README.read_text())):
        ports = {}  # the README's port -> this section's free port

        def local(code):
            def port(m):
                if m.group(1) not in ports:
                    ports[m.group(1)] = free_port()
                return f"127.0.0.1:{ports[m.group(1)]}"

            return LOOPBACK_PORT.sub(port, code)

        background, interpreter = [], None
        try:
            for k, item in enumerate(items):
                log_path = logs / f"s{s}-b{k}.log"
                if isinstance(item, Output):
                    path = work / item.path
                    assert path.exists(), f"README.md:{item.line}: {item.path} was not written by the blocks before it"
                    fresh = path.read_text()
                    if comparable(item.text, strict) != comparable(fresh, strict):
                        pytest.fail(
                            f"README.md:{item.line}: the pasted {item.path} is not what the blocks above produce "
                            f"(wall-s cells aside); paste this run's, or set CCQD_README_NUMBERS=structure on a "
                            f"machine whose numbers differ:\n--- README\n{item.text}--- this run\n{fresh}"
                        )
                    continue
                if item.setup:
                    continue  # one-time setup, stood in for by this virtualenv (checked above)
                code = local(item.code)
                if item.background:
                    script = logs / f"s{s}-b{k}.{'py' if item.lang == 'python' else 'sh'}"
                    script.write_text(code)
                    args = [sys.executable, "-u", str(script)] if item.lang == "python" else ["bash", "-euo", "pipefail", str(script)]
                    log = open(log_path, "w")
                    proc = subprocess.Popen(args, cwd=work, env=env, stdin=subprocess.DEVNULL, stdout=log,
                                            stderr=subprocess.STDOUT, start_new_session=True)
                    log.close()
                    background.append((item, proc, log_path))
                    endpoint = re.search(r"tcp/127\.0\.0\.1:\d+", code)
                    assert endpoint, f"{item.where()}: a background block names its endpoint (tcp/127.0.0.1:PORT)"
                    wait_ready(item, proc, endpoint.group(0), log_path)
                elif item.lang == "sh":
                    with open(log_path, "w") as log:
                        try:
                            r = subprocess.run(["bash", "-euo", "pipefail", "-c", code], cwd=work, env=env,
                                               stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                               timeout=BLOCK_TIMEOUT)
                        except subprocess.TimeoutExpired:
                            pytest.fail(f"{item.where()} did not finish within {BLOCK_TIMEOUT} s:\n{tail(log_path)}")
                    if r.returncode != 0:
                        pytest.fail(f"{item.where()} exited {r.returncode}:\n{code}\n{tail(log_path)}")
                else:
                    if interpreter is None:
                        ilog = open(logs / f"s{s}-python.log", "w")
                        interpreter = Interpreter(work, env, ilog)
                        ilog.close()
                    interpreter.run(Block(item.lang, code, item.line, False), logs / f"s{s}-python.log")
            for item, proc, log_path in background:
                if proc.poll() is not None:
                    pytest.fail(f"{item.where()} stopped ({proc.returncode}) before its section ended:\n{tail(log_path)}")
        finally:
            if interpreter is not None:
                interpreter.stop()
            for _, proc, _ in background:
                stop_group(proc)
