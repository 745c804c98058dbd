"""Transport security end to end: a `factory coordinator --secure` on a TLS endpoint with
credentials and access control by role; clients without credentials, with wrong ones, without
TLS and with another role get nothing, each refusal is counted in `factory status`; a worker
with the worker role completes the run."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
import time

import pytest
import zenoh
from conftest import ROOT
from factory_helpers import env, factory, free_endpoint, last_json, wait_for, write_config

from factory.queue import keys
from schemas import physim_pb2 as pbm


def _client(folder, endpoint: str, user: str | None = None, password: str | None = None, *, tls: bool = True):  # type: ignore[no-untyped-def]
    conf = {"mode": "client", "connect": {"endpoints": [endpoint if tls else endpoint.replace("tls/", "tcp/")]},
            "listen": {"endpoints": []}, "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": {"root_ca_certificate": str(folder / "ca.crt")}}}}
    if user is not None:
        conf["transport"]["auth"] = {"usrpwd": {"user": user, "password": password}}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


def _answers(session, key: str, payload: bytes = b"", timeout: float = 1.5) -> list[bytes]:  # type: ignore[no-untyped-def]
    return [r.ok.payload.to_bytes() for r in session.get(key, payload=payload, timeout=timeout) if r.ok is not None]


def test_certs_folder(tmp_path):
    from cryptography import x509

    out = factory("certs", str(tmp_path / "sec"), "--host", "coordinator.example", "--host", "10.0.0.1",
                  "--user", "w1:worker", "--user", "ops:reader+admin")
    info = last_json(out.stdout)
    folder = tmp_path / "sec"
    assert info["users"] == {"w1": ["worker"], "ops": ["reader", "admin"]}
    for secret in ("ca.key", "router.key", "users.txt", "coordinator-credentials.json", "clients/w1.json5"):
        assert stat.S_IMODE((folder / secret).stat().st_mode) == 0o600, secret
    ca = x509.load_pem_x509_certificate((folder / "ca.crt").read_bytes())
    cert = x509.load_pem_x509_certificate((folder / "router.crt").read_bytes())
    cert.verify_directly_issued_by(ca)
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "coordinator.example" in sans.get_values_for_type(x509.DNSName)
    assert {str(a) for a in sans.get_values_for_type(x509.IPAddress)} >= {"10.0.0.1", "127.0.0.1"}
    users = dict(line.split(":") for line in (folder / "users.txt").read_text().split())
    assert set(users) == {"w1", "ops"} and len(set(users.values())) == 2
    w1 = json.loads((folder / "clients" / "w1.json5").read_text())
    assert w1["transport"]["auth"]["usrpwd"] == {"user": "w1", "password": users["w1"]}
    bad = factory("certs", str(tmp_path / "x"), "--user", "w1:root", check=False)
    assert bad.returncode == 2 and "--user" in bad.stderr and "root" in bad.stderr


def test_exposed_endpoints_need_tls_credentials_and_acl(tmp_path):
    cfg = str(write_config(tmp_path, scenes=1))
    for listen in ("tcp/0.0.0.0:7999", "tls/0.0.0.0:7999"):
        bad = factory("coordinator", "--config", cfg, "--out", str(tmp_path / "runs"), "--listen", listen, check=False)
        assert bad.returncode == 2, bad.stderr
        assert "--listen" in bad.stderr and "--secure" in bad.stderr and "--insecure" in bad.stderr
        assert not (tmp_path / "runs" / "small" / "jobs.sqlite").exists()  # refused before any job exists
    from factory.queue.security import check_exposure, config_getter, is_loopback

    assert is_loopback("tcp/127.0.0.1:7447") and is_loopback("tls/localhost:1") and is_loopback("tcp/[::1]:7447")
    assert not is_loopback("tcp/0.0.0.0:7447") and not is_loopback("tls/10.0.0.1:7447")
    check_exposure(["tcp/0.0.0.0:7447"], config_getter(None), insecure=True)  # said --insecure


@pytest.mark.slow
def test_secure_coordinator_refuses_and_counts(tmp_path):
    folder = tmp_path / "sec"
    factory("certs", str(folder))
    users = dict(line.split(":") for line in (folder / "users.txt").read_text().split())
    endpoint = free_endpoint().replace("tcp/", "tls/")
    cfg = write_config(tmp_path, scenes=2)
    coord = subprocess.Popen([sys.executable, "-m", "factory.cli", "coordinator", "--config", str(cfg), "--out", str(tmp_path / "runs"),
                              "--listen", endpoint, "--secure", str(folder), "--keep-serving"],
                             cwd=ROOT, env=env(), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    spawned: list[subprocess.Popen] = []
    try:
        def status(user: str = "admin") -> dict:
            try:
                with _client(folder, endpoint, user, users[user]) as s:
                    got = _answers(s, keys.status("small"))
            except zenoh.ZError:  # not listening yet
                return {}
            return json.loads(got[0]) if got else {}

        def status_of(run: str) -> dict:
            with _client(folder, endpoint, "admin", users["admin"]) as s:
                got = _answers(s, keys.status(run))
            return json.loads(got[0]) if got else {}

        wait_for(lambda: coord.poll() is not None or status(), 30, "the secure coordinator answering status")
        assert coord.poll() is None
        # no credentials, an unknown user, a wrong password, no TLS: no session at all
        for args, kw in ((((None, None)), {}), (("mallory", "x"), {}), (("worker", "wrong"), {}),
                         (("worker", users["worker"]), {"tls": False})):
            with pytest.raises(zenoh.ZError):
                _client(folder, endpoint, *args, **kw)
        # the reader role: status yes; claims, results, leases, assets, liveliness no
        with _client(folder, endpoint, "reader", users["reader"]) as r:
            assert json.loads(_answers(r, keys.status("small"))[0])["run"] == "small"
            claim = pbm.ClaimRequest(worker_id="r", kind="simulate").SerializeToString()
            assert _answers(r, keys.claim("small", "simulate"), claim) == []
            forged = pbm.Result(job_id="simulate-000000", worker_id="r", payload=b"x").SerializeToString()
            assert _answers(r, keys.result("small", "simulate-000000"), forged) == []
            assert _answers(r, f"{keys.PREFIX}/small/asset/{'0' * 64}") == []
            r.put(keys.lease("small", "simulate-000000"), pbm.Lease(job_id="simulate-000000", worker_id="r").SerializeToString())
            token = r.liveliness().declare_token(keys.alive("small", "simulate", "r"))
            time.sleep(0.5)
            token.undeclare()
        # the worker role reads neither status nor the store
        with _client(folder, endpoint, "worker", users["worker"]) as w:
            assert _answers(w, keys.status("small")) == []
            assert _answers(w, keys.store_read("small", "index")) == []

        # cancelling the run needs the admin role: the reader and the worker are refused
        for user in ("reader", "worker"):
            no = factory("cancel", "--connect", endpoint, "--run", "small", "--zenoh-config",
                         str(folder / "clients" / f"{user}.json5"), check=False)
            assert no.returncode == 1 and "admin role" in " ".join(no.stderr.split()), no.stderr

        def refused() -> dict:
            return status().get("refused", {})

        want = {"auth_missing_credentials", "auth_unknown_user", "auth_wrong_password", "tls_handshake",
                "acl_denied_query_claim", "acl_denied_query_result", "acl_denied_query_asset", "acl_denied_put_lease",
                "acl_denied_query_status", "acl_denied_query_store", "acl_denied_query_admin"}
        wait_for(lambda: want <= set(refused()), 10, f"refusals counted: {want}")
        st = status()
        assert "r" not in st["workers"] and st["counts"]["simulate"].get("leased", 0) == 0
        # a run submitted to the fleet with the admin's credentials joins the router and is served;
        # one submitted with a worker's is refused by the ACL (no worker ever sees it)
        other, forged = write_config(tmp_path, name="other", scenes=1), write_config(tmp_path, name="forged", scenes=1)

        def submit(cfg_path, user: str) -> subprocess.Popen:
            spawned.append(subprocess.Popen([sys.executable, "-m", "factory.cli", "coordinator", "--config", str(cfg_path), "--out",
                                     str(tmp_path / "runs"), "--connect", endpoint, "--zenoh-config", str(folder / "clients" / f"{user}.json5")],
                                    cwd=ROOT, env=env(), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
            return spawned[-1]

        submitted, refused_run = submit(other, "admin"), submit(forged, "worker")
        wait_for(lambda: submitted.poll() is not None or bool(status_of("other")), 30, "the submitted run answering")
        wait_for(lambda: any(k.startswith("acl_denied_declare") for k in refused()), 10, "the forged run's declarations refused")
        assert status_of("forged") == {} and refused_run.poll() is None  # it waits, served by nobody
        refused_run.kill()
        refused_run.communicate()
        time.sleep(1.0)  # its last refused messages counted
        before = refused()
        # a worker with the worker role makes both runs; it triggers no refusal
        worker = subprocess.run([sys.executable, "-m", "factory.cli", "worker", "--connect", endpoint, "--exit-when-done",
                                 "--zenoh-config", str(folder / "clients" / "worker.json5")],
                                cwd=ROOT, env=env(), stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=300)
        assert worker.returncode == 0, worker.stderr[-3000:]
        st = status()
        assert st["done"] and st["images"] == 4 and not st["failures"] and st["rejected"] == {}
        assert refused() == before
        out, err = submitted.communicate(timeout=60)
        assert submitted.returncode == 0 and last_json(out)["images"] == 2, err[-3000:]
        # `factory status` with the reader's config shows the counts
        shown = factory("status", "--connect", endpoint, "--run", "small", "--json", "--zenoh-config",
                        str(folder / "clients" / "reader.json5"))
        assert last_json(shown.stdout)[0]["refused"]["auth_wrong_password"] >= 1
        assert "refused by the transport" in shown.stdout + shown.stderr
        # the admin may cancel (here a finished run: nothing to cancel, and it stays finished)
        ok = factory("cancel", "--connect", endpoint, "--run", "small", "--zenoh-config", str(folder / "clients" / "admin.json5"))
        assert last_json(ok.stdout)[0] == {"run": "small", "cancelled": 0, "reason": "the run had already finished", "already": True}
        assert status()["cancelled"] is None and status()["failed"] == 0
    finally:
        for proc in spawned:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        coord.terminate()
        out, err = coord.communicate(timeout=30)
    assert "factory.security: refused (auth_wrong_password)" in out + err


@pytest.mark.slow
def test_mutual_tls_needs_a_client_certificate_from_the_ca(tmp_path):
    """--mtls: a client with the right credentials but no certificate of the CA gets no
    session (counted as a TLS refusal); the worker's config from `factory certs --mtls`
    carries its certificate and makes the run."""
    folder = tmp_path / "sec"
    factory("certs", str(folder), "--mtls")
    users = dict(line.split(":") for line in (folder / "users.txt").read_text().split())
    assert (folder / "clients" / "worker.crt").is_file()
    endpoint = free_endpoint().replace("tcp/", "tls/")
    cfg = write_config(tmp_path, scenes=1)
    coord = subprocess.Popen([sys.executable, "-m", "factory.cli", "coordinator", "--config", str(cfg), "--out", str(tmp_path / "runs"),
                              "--listen", endpoint, "--secure", str(folder), "--mtls"],
                             cwd=ROOT, env=env(), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        def admin_status() -> dict:
            conf = json.loads((folder / "clients" / "admin.json5").read_text())
            conf["connect"] = {"endpoints": [endpoint]}
            try:
                with zenoh.open(zenoh.Config.from_json5(json.dumps(conf))) as s:
                    got = _answers(s, keys.status("small"))
            except zenoh.ZError:
                return {}
            return json.loads(got[0]) if got else {}

        wait_for(lambda: coord.poll() is not None or admin_status(), 30, "the mTLS coordinator answering its admin")
        with pytest.raises(zenoh.ZError):  # the CA trusted and the password right, but no client certificate
            _client(folder, endpoint, "worker", users["worker"])
        wait_for(lambda: admin_status().get("refused", {}).get("tls_no_client_certificate", 0) >= 1, 10, "the mTLS refusal counted")
        worker = subprocess.run([sys.executable, "-m", "factory.cli", "worker", "--connect", endpoint, "--exit-when-done",
                                 "--zenoh-config", str(folder / "clients" / "worker.json5")],
                                cwd=ROOT, env=env(), stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=300)
        assert worker.returncode == 0, worker.stderr[-3000:]
        out, err = coord.communicate(timeout=60)
    finally:
        if coord.poll() is None:
            coord.kill()
            coord.communicate()
    assert coord.returncode == 0, err[-3000:]
    assert last_json(out)["images"] == 2 and last_json(out)["failures"] == 0


@pytest.mark.slow
def test_forged_grants_in_live_workers_names_change_nothing(tmp_path):
    """An attacker holding the worker credential (every worker host has it) reads what it can and,
    for the whole run, forges results (OK, FATAL, ERROR, RETRY, RELEASE), lease renewals and claims
    in the live workers' names, with their real job ids and attempts: none carries a grant's
    token, so the run completes with every scene, the dataset equals an undisturbed run's, and
    every forgery is counted by reason."""
    import os
    import random

    from factory_helpers import dataset

    folder = tmp_path / "sec"
    factory("certs", str(folder))
    users = dict(line.split(":") for line in (folder / "users.txt").read_text().split())
    scenes = 12  # long enough for the attack to span most of the run
    cfg = write_config(tmp_path, scenes=scenes)
    factory("up", "--config", str(cfg), "--workers", "1", "--out", str(tmp_path / "reference"))  # the undisturbed dataset
    endpoint = free_endpoint().replace("tcp/", "tls/")
    log = (tmp_path / "coordinator.log").open("w")  # read at the end: a pipe nobody reads would fill and block it
    coord = subprocess.Popen([sys.executable, "-m", "factory.cli", "coordinator", "--config", str(cfg), "--out", str(tmp_path / "runs"),
                              "--listen", endpoint, "--secure", str(folder), "--keep-serving"],
                             cwd=ROOT, env=env(), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, text=True)
    workers: list[subprocess.Popen] = []
    forged = {"result": 0, "lease": 0, "claim": 0}
    sessions: list = []
    try:
        admin = _client(folder, endpoint, "admin", users["admin"]) if wait_for(
            lambda: coord.poll() is not None or _try_client(folder, endpoint), 30, "the secure coordinator listening") else None
        assert coord.poll() is None and admin is not None
        sessions.append(admin)

        def status() -> dict:
            got = _answers(admin, keys.status("small"), timeout=10.0)
            return json.loads(got[0]) if got else {}

        wait_for(status, 30, "status")
        attacker = _client(folder, endpoint, "worker", users["worker"])
        reader = _client(folder, endpoint, "worker", users["worker"])  # a second session of it, that only listens
        sessions += [attacker, reader]
        # what the worker role lets it read: no status, no store, no liveliness, no one's leases,
        # and it may not serve the coordinator's keys in its place
        seen: list[bytes] = []
        spy = reader.declare_subscriber(f"{keys.PREFIX}/small/lease/**", lambda sample: seen.append(sample.payload.to_bytes()))
        alive_seen: list[str] = []
        alive_spy = reader.liveliness().declare_subscriber(f"{keys.PREFIX}/small/alive/**",
                                                             lambda sample: alive_seen.append(str(sample.key_expr)))
        asked: list[str] = []
        fake = reader.declare_queryable(f"{keys.PREFIX}/small/claim/*", lambda query: asked.append(str(query.key_expr)) or query.reply(
            query.key_expr, pbm.ClaimReply(has_job=True, job=pbm.Job(job_id="simulate-000000", kind="simulate")).SerializeToString()))
        workers = [subprocess.Popen([sys.executable, "-m", "factory.cli", "worker", "--connect", endpoint, "--exit-when-done",
                                     "--id", f"victim-{i}", "--zenoh-config", str(folder / "clients" / "worker.json5")],
                                    cwd=ROOT, env=env(), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                    text=True) for i in range(2)]
        assert _answers(attacker, keys.status("small")) == [] and _answers(attacker, keys.store_read("small", "index")) == []
        assert [r for r in reader.liveliness().get(f"{keys.PREFIX}/small/alive/**", timeout=2.0) if r.ok is not None] == []
        # the victims' ids as an attacker might learn them elsewhere (here: from the admin's status),
        # acted on once each has claimed (seen for a second: a worker claims within a fraction of
        # one once its token is seen; an id squatted before its worker's first claim would lock
        # that worker out, see docs/security.md)
        first_seen: dict[str, float] = {}
        spoofed = []
        rng = random.Random(7)
        job_ids = [f"{k}-{i:06d}" for k in ("simulate", "render") for i in range(scenes)]
        while True:
            st = status()
            if st.get("done"):
                break
            now = time.time()
            for w in st.get("workers", {}):
                first_seen.setdefault(w, now)
            victims = [w for w, t in first_seen.items() if now - t > 1.0]
            for w in victims:
                if w not in {v for v, _ in spoofed}:  # keep their liveliness up as well, after they leave
                    spoofed += [(w, attacker.liveliness().declare_token(keys.alive("small", k, w))) for k in ("simulate", "render")]
                for job in rng.sample(job_ids, 4):
                    for attempt in (1, 2):
                        token = rng.choice([b"", os.urandom(16)])
                        for status_ in (pbm.Result.OK, pbm.Result.FATAL, pbm.Result.ERROR, pbm.Result.RETRY, pbm.Result.RELEASE):
                            res = pbm.Result(job_id=job, worker_id=w, attempt=attempt, status=status_, error="forged",
                                             payload=b"\xff" * 8, grant_token=token, next_kind="simulate")
                            acks = _answers(attacker, keys.result("small", job), res.SerializeToString(), timeout=30.0)
                            forged["result"] += 1
                            assert acks and not pbm.ResultAck.FromString(acks[0]).accepted, (res, status())
                        lease = pbm.Lease(job_id=job, worker_id=w, attempt=attempt, grant_token=token).SerializeToString()
                        attacker.put(keys.lease("small", job), lease, congestion_control=zenoh.CongestionControl.BLOCK)
                        forged["lease"] += 1
                for kind in ("simulate", "render"):
                    req = pbm.ClaimRequest(worker_id=w, kind=kind, max_jobs=4, claimant=os.urandom(32))
                    replies = [pbm.ClaimReply.FromString(b)
                               for b in _answers(attacker, keys.claim("small", kind), req.SerializeToString(), timeout=30.0)]
                    forged["claim"] += 1
                    assert replies and not any(r.has_job for r in replies), replies
            time.sleep(0.05)
        for w in workers:
            _, err = w.communicate(timeout=120)
            assert w.returncode == 0, err[-3000:]
        assert forged["result"] > 0 and forged["claim"] > 0, forged
        want = {"result_bad_token": forged["result"], "lease_bad_token": forged["lease"], "claim_foreign_session": forged["claim"]}

        def got(st: dict) -> dict:
            # a forged result for a render job its scene has not yet added is refused as unknown
            rej = st["rejected"]
            return {"result_bad_token": rej.get("result_bad_token", 0) + rej.get("result_unknown_job", 0),
                    "lease_bad_token": rej.get("lease_bad_token", 0), "claim_foreign_session": rej.get("claim_foreign_session", 0)}

        deadline = time.time() + 60  # the last puts may still be on their way on a loaded machine
        while not all(got(st := status())[k] >= n for k, n in want.items()) and time.time() < deadline:
            time.sleep(0.2)
        assert got(st) == want, (want, st["rejected"])
        assert set(st["rejected"]) <= set(want) | {"lease_stale", "result_unknown_job"}, st["rejected"]  # (a renewal crossing its own result)
        assert st["done"] and st["failed"] == 0 and st["images"] == 2 * scenes, st
        assert seen == [] and alive_seen == [] and asked == []  # no lease (with its token), no worker id, no claim reached it
        for _, tok in spoofed:
            tok.undeclare()
        spy.undeclare()
        alive_spy.undeclare()
        fake.undeclare()
    finally:
        for session in sessions:
            session.close()
        for w in workers:
            if w.poll() is None:
                w.kill()
                w.communicate()
        coord.terminate()
        coord.wait(timeout=30)
        log.close()
        print((tmp_path / "coordinator.log").read_text()[-6000:])  # shown when the test fails
    assert dataset(tmp_path / "runs" / "small") == dataset(tmp_path / "reference" / "small")


def _try_client(folder, endpoint: str) -> bool:  # type: ignore[no-untyped-def]
    users = dict(line.split(":") for line in (folder / "users.txt").read_text().split())
    try:
        _client(folder, endpoint, "admin", users["admin"]).close()
        return True
    except zenoh.ZError:
        return False
