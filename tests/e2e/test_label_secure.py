"""`factory label` behind the transport security: with `--secure` its local register workers
get a user whose roles let them read the capture through the store API (`trainer`: worker +
reader) and label the real APC scene; a listener other hosts reach is refused without TLS,
credentials and the ACL, also when the label coordinator joins a router (`--connect`)."""

from __future__ import annotations

import re
from pathlib import Path

from factory_helpers import factory, free_endpoint, last_json
from test_label import CONFIG, capture  # noqa: F401 - the imported APC capture fixture, made once per module


def test_secure_label_workers_read_the_capture_and_label_it(capture: Path, shared_data: Path, tmp_path: Path) -> None:  # noqa: F811 (the fixture imported above)
    certs = tmp_path / "certs"
    factory("certs", str(certs))
    out = tmp_path / "apc-auto"
    # the joke book alone: the transport is what is tested here (test_label labels all three)
    one = tmp_path / "apc_book.toml"
    text = CONFIG.read_text().replace('"../../shared/', f'"{shared_data.parent}/')
    one.write_text(re.sub(r"(?m)^only = \[.*\]$", 'only = ["laugh_out_loud_joke_book"]', text))
    endpoint = free_endpoint().replace("tcp/", "tls/")  # loopback TLS: the certificate names 127.0.0.1
    proc = factory("label", "--on", str(capture), "--config", str(one), "--boxes", "gt", "--out", str(out),
                   "--background", str(shared_data / "apc" / "bins" / "binB.ply"), "--secure", str(certs),
                   "--listen", endpoint, timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = last_json(proc.stdout)
    assert report["summary"]["failures"] == 0
    accepted = [o for o in report["objects"] if o["accepted"]]
    assert [o["class"] for o in accepted] == ["laugh_out_loud_joke_book"] and report["pairs"] > 0, report["objects"]


def test_label_refuses_an_exposed_listener_as_the_coordinator_does(capture: Path, tmp_path: Path) -> None:  # noqa: F811
    router = free_endpoint()  # nothing listens there: the refusal comes before any session
    exposed = free_endpoint().replace("127.0.0.1", "0.0.0.0")
    for extra in (["--connect", router, "--listen", exposed], ["--listen", exposed]):
        out = tmp_path / "apc-auto"
        bad = factory("label", "--on", str(capture), "--config", str(CONFIG), "--out", str(out), *extra, timeout=60, check=False)
        assert bad.returncode == 2, (extra, bad.stderr[-3000:])
        said = " ".join(bad.stderr.split())
        assert "--listen" in said and "--secure" in said and "--insecure" in said, said
        assert not out.exists()  # refused before any job, shard or folder exists
    bad = factory("label", "--on", str(capture), "--config", str(CONFIG), "--out", str(tmp_path / "x"), "--connect", router,
                  "--secure", str(tmp_path / "certs"), timeout=60, check=False)
    assert bad.returncode == 2 and "--secure" in bad.stderr and "--zenoh-config" in " ".join(bad.stderr.split())
    assert not (tmp_path / "x").exists()
