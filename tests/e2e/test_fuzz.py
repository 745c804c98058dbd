"""Fuzzing every key a live coordinator serves: claims, leases, results (single and batched),
status, store reads and assets, at least 10,000 generated and mutated messages per key
(hypothesis, derandomized). Afterwards the coordinator still serves, nothing of a fuzzed
message is stored or done, every refusal that reached a handler is counted, and a real worker
completes the run."""

from __future__ import annotations

import hashlib
import json
import logging
import random
import threading
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Any

import pytest
import zenoh
from factory_helpers import dataset, free_endpoint, spawn_worker, wait_for, write_config
from hypothesis import HealthCheck, Phase, Verbosity, given, settings
from hypothesis import strategies as st

from factory.coordinator import MAX_CLAIM_BYTES, MAX_JOBS_PER_CLAIM, MAX_LEASE_BYTES, Coordinator
from factory.coordinator.common import MAX_CLAIMANT_BYTES, MIN_CLAIMANT_BYTES
from factory.pipelines.generate import GeneratePipeline
from factory.queue import keys
from factory.queue.session import make_config, payload_bytes
from factory.scene.load import load_config
from factory.store.reader import iter_messages
from schemas import physim_pb2 as pbm

pytestmark = pytest.mark.slow

PER_KEY = 10_000  # generated and mutated messages per key
VARIANTS = 4  # messages per key in one hypothesis example: the generated one and three mutations of it
WINDOW = 64  # queries in flight at once: replies are checked afterwards, not waited on one by one
QUERY_TIMEOUT_S = 1.0  # only a query nothing answers waits this long: replies are not waited on one by one
SERVED_TIMEOUT_S = 10.0  # a query the coordinator serves: its reply may be slow on a loaded machine, never missing
MAX_RESULT_BYTES = 8 * 1024 * 1024  # the coordinator's result bound in this test (the real worker's results are far smaller)
HOLDER = "fuzz-holder-7c1e9a4b02d3f5a6"  # the one fuzz worker that holds a lease; generated ids never name it
HOLDER_CLAIMANT = b"fuzz-holder-claimant-secret-0001"  # its session's claimant secret (32 bytes)
FAMILIES = ("claim", "lease", "result", "batch", "status", "store", "asset")
# the coordinator queryable (`<what>/*`) each queried family's keys are meant for
SERVES = {"claim": "claim", "result": "result", "batch": "result", "status": "status", "store": "store/read", "asset": "asset"}

U32 = st.integers(0, 2**32 - 1)
U64 = st.integers(0, 2**64 - 1)
DOUBLES = st.floats(allow_nan=True, allow_infinity=True)
FORBIDDEN_IN_CHUNK = "/*$?#"


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _tag(field_no: int, wire: int) -> bytes:
    return _varint((field_no << 3) | wire)


def _chunk(text: str) -> str:
    """Any text as one key-expression chunk (no separators or wildcards)."""
    return "".join(c for c in text if c not in FORBIDDEN_IN_CHUNK) or "x"


def _valid_key(key: str) -> tuple[str, bool]:
    """The key canonised (`**/**` is `**`), or, where it is no key expression at all, with its
    wildcards dropped; and whether it had to be changed so."""
    try:
        return str(zenoh.KeyExpr.autocanonize(key)), False
    except Exception:  # noqa: BLE001
        return "/".join(_chunk(c) for c in key.split("/")), True


# ------------------------------------------------------------------ strategies
# hypothesis draws each message's shape (fields, ids, kinds, path segments) and a seed; the
# seeded random.Random mutates it (cheap: a few draws per message instead of dozens)
CHUNKS = st.text(min_size=1, max_size=40).map(_chunk)
TEXTS = st.text(max_size=32)
SEEDS = st.integers(0, 2**32 - 1)
WORKERS = st.one_of(st.just(""), st.sampled_from(["w", "real", "mallory", "worker-1", " ", "\x00", "w\n"]), TEXTS).filter(
    lambda w: "holder" not in w)
LEASE_WORKERS = st.one_of(WORKERS, st.just(HOLDER))  # a lease only renews: the holder's own name may be fuzzed there
ATTEMPTS = st.one_of(st.sampled_from([0, 1, 2, 3]), U32)
# grant tokens a fuzzer can have: none, made up, of the wrong length (the held grant's own token
# is used only where the rest of the message is not its grant's: forged_by_holder, leases)
TOKENS = st.one_of(st.just(b""), st.binary(min_size=16, max_size=16), st.binary(max_size=40))
CLAIMANTS = st.one_of(st.just(b""), st.binary(min_size=16, max_size=64), st.binary(max_size=80))
STATUSES = st.one_of(st.sampled_from([0, 1, 2, 3]), st.integers(-2**31, 2**31 - 1))  # proto3 enums are open
NUMBERS = st.one_of(st.integers(0, 3).map(str), st.integers(0, 2**80).map(str),
                    st.text(alphabet="0123456789\u00b2\u00b3\u00b9\u0660\u0661\u0662\u0966\u0967\uff11", min_size=1, max_size=6),
                    st.sampled_from(["-1", "+1", " 1", "1.0", "0x1", "1e3", "00", "9" * 5000, str(2**32), str(2**64)]))
ODD_NUMBERS = ["0", "1", "-1", "00", "\u00b2", "\u0661", "1.5", str(2**32 - 1), str(2**32), str(2**64), "9" * 4301]
STORE_WORDS = ["index", "checkpoint", "scene", "scenes", "sample", "0", "1", "*", "**", "_wake", "..", "read"]
STORE_PARTS = st.one_of(
    st.just(("index",)), st.just(("checkpoint",)),
    st.tuples(st.just("scene"), NUMBERS), st.tuples(st.just("sample"), NUMBERS, NUMBERS),
    st.tuples(st.just("scenes"), NUMBERS, NUMBERS),
    st.lists(CHUNKS, min_size=1, max_size=4).map(tuple), st.lists(st.sampled_from(STORE_WORDS), min_size=1, max_size=4).map(tuple))
SHA_LIKE = st.one_of(
    st.binary(min_size=32, max_size=32).map(bytes.hex), st.binary(min_size=32, max_size=32).map(lambda b: b.hex().upper()),
    st.text(alphabet="0123456789abcdef", min_size=1, max_size=80), CHUNKS,
    TEXTS.map(lambda t: hashlib.sha256(t.encode()).hexdigest()), st.sampled_from(["*", "**", "a$*"]))
PAYLOADS = st.one_of(st.just(b""), st.binary(max_size=200),
                     st.builds(lambda i, s: pbm.SceneState(scene_index=i, seed=s, settled=True).SerializeToString(), U32, U64),
                     st.builds(lambda i: pbm.RenderOutput(scene_index=i).SerializeToString(), U32))
MUTATIONS = ("flip", "flip", "truncate", "extend", "insert", "unknown_field", "bad_wire", "huge_len", "endless_varint", "twice",
             "random", "empty")


def mutate(rng: random.Random, base: bytes) -> bytes:
    """A message's bytes flipped, truncated, extended, spliced, with an unknown or an invalid
    field, a huge declared length, an endless varint, twice over, or replaced."""
    op = rng.choice(MUTATIONS)
    if op == "flip":
        b = bytearray(base or b"\x00")
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(len(b))] ^= rng.randint(1, 255)
        return bytes(b)
    if op == "truncate":
        return base[:rng.randrange(len(base))] if base else b""
    if op == "extend":
        return base + rng.randbytes(rng.randint(1, 64))
    if op == "insert":
        i = rng.randint(0, len(base))
        return base[:i] + rng.randbytes(rng.randint(1, 16)) + base[i:]
    if op == "unknown_field":  # well-formed: a field the schema does not know is parsed and kept aside
        wire = rng.choice([0, 1, 2, 5])
        value = {0: _varint(rng.getrandbits(64)), 1: rng.randbytes(8), 5: rng.randbytes(4)}.get(wire)
        if value is None:
            blob = rng.randbytes(rng.randint(0, 32))
            value = _varint(len(blob)) + blob
        return base + _tag(rng.randint(16, 2**29 - 1), wire) + value
    if op == "bad_wire":  # groups and the two undefined wire types
        return base + _tag(rng.randint(1, 2**29 - 1), rng.choice([3, 4, 6, 7])) + rng.randbytes(rng.randint(0, 8))
    if op == "huge_len":  # a length-delimited field that declares far more bytes than follow
        rest = rng.randbytes(rng.randint(0, 16))
        bad = _tag(rng.randint(1, 12), 2) + _varint(rng.choice([len(rest) + 1, 2**31, 2**32 + 5, rng.randint(len(rest) + 1, 2**64 - 1)])) + rest
        return bad + base if rng.random() < 0.5 else base + bad
    if op == "endless_varint":
        return base + _tag(rng.randint(1, 12), 0) + b"\xff" * rng.randint(10, 24) + rng.randbytes(rng.randint(0, 2))
    if op == "twice":  # two messages back to back merge into one (the last value wins)
        return base + base
    if op == "random":
        return rng.randbytes(rng.randint(1, 300))
    return b""


def mutate_chunk(rng: random.Random, chunk: str) -> str:
    """A key chunk one character off, cut, doubled, upper-cased or replaced by an odd number."""
    op = rng.randrange(6)
    if op == 0 and chunk:
        i = rng.randrange(len(chunk))
        return _chunk(chunk[:i] + chr(rng.choice([rng.randint(32, 126), rng.randint(0x80, 0x2FFF)])) + chunk[i + 1:])
    if op == 1:
        return _chunk(chunk[:rng.randrange(len(chunk))] if len(chunk) > 1 else chunk + "0")
    if op == 2:
        return chunk + chunk
    if op == 3:
        return chunk.upper()
    return rng.choice(ODD_NUMBERS)


def fuzz_strategies(run: str, job_ids: list[str], kinds: list[str], held: str, assets: list[str],
                    held_token: bytes) -> dict[str, Any]:
    """One strategy per key; each draws VARIANTS (key, or (key, parameters) for a selector;
    payload): a generated message, then mutations of it."""
    any_job = st.one_of(st.sampled_from(job_ids + ["_batch", "_wake", "simulate-999999", "render-", "-1"]), CHUNKS)
    result_jobs = st.one_of(st.just(held), any_job)
    any_kind = st.one_of(st.sampled_from(kinds + ["train", "register", "noop", "_wake", "", "SIMULATE", "simulate "]), TEXTS)
    next_kinds = st.one_of(st.sampled_from(kinds), TEXTS)
    key_kinds = st.one_of(st.sampled_from(kinds + ["train", "register", "noop", "_wake", "*", "**", "a$*", "x/y", "simulate/extra"]),
                          CHUNKS)
    other_messages = st.sampled_from([
        pbm.Lease(job_id=held, worker_id="w", attempt=1), pbm.Job(job_id=held, run=run, kind="simulate", attempt=1, grant_token=b"t" * 16),
        pbm.ClaimReply(has_job=True, job=pbm.Job(job_id=held)), pbm.ResultAck(accepted=True), pbm.ClaimRequest(worker_id="w", kind="render"),
        pbm.SceneState(scene_index=0, settled=True), pbm.ResultBatch(results=[pbm.Result(job_id=held, worker_id="w")]),
    ]).map(lambda m: m.SerializeToString())
    sha_like = SHA_LIKE
    if assets:  # one of the run's own assets, one character off (the real one would be served)
        sha_like = st.one_of(SHA_LIKE, st.builds(lambda s, i, c: s[:i] + c + s[i + 1:], st.sampled_from(assets), st.integers(0, 63),
                                                 st.sampled_from("0123456789abcdefX")).filter(lambda s: s not in assets))

    def variants(key: Any, base: bytes, rng: random.Random) -> list[tuple[Any, bytes]]:
        return [(key, base)] + [(key, mutate(rng, base)) for _ in range(VARIANTS - 1)]

    def a_result(draw: Any, job_id: str) -> pbm.Result:
        return pbm.Result(job_id=job_id, worker_id=draw(WORKERS), attempt=draw(ATTEMPTS), status=draw(STATUSES), error=draw(TEXTS),
                          retry_delay_s=draw(DOUBLES), payload=draw(PAYLOADS), duration_s=draw(DOUBLES), next_kind=draw(next_kinds),
                          next_max_jobs=draw(U32), grant_token=draw(TOKENS))

    def forged_by_holder(rng: random.Random, payload: bytes) -> pbm.Result:
        """The lease holder's name and its real job: with its real attempt and a wrong or missing
        token, or with its real token and an attempt it never got. Sent as is, never mutated."""
        status = rng.choice([0, 0, 1, 2, 3, 4, rng.randint(5, 2**31 - 1)])
        if rng.random() < 0.5:
            wrong = rng.choice([b"", rng.randbytes(16), rng.randbytes(rng.randint(1, 40)), bytes(b ^ 0xFF for b in held_token)])
            return pbm.Result(job_id=held, worker_id=HOLDER, attempt=1, status=status, payload=payload, next_kind=rng.choice(kinds),
                              grant_token=wrong)
        return pbm.Result(job_id=held, worker_id=HOLDER, attempt=rng.choice([0, 2, 3, rng.randint(2, 2**32 - 1)]),
                          status=status, payload=payload, next_kind=rng.choice(kinds), grant_token=held_token)

    @st.composite
    def claim(draw: Any) -> list[tuple[Any, bytes]]:
        kind = draw(key_kinds)
        if draw(st.integers(0, 7)) == 0:
            base = draw(other_messages)
        else:
            body_kind = kind if draw(st.booleans()) else draw(any_kind)
            base = pbm.ClaimRequest(worker_id=draw(WORKERS), kind=body_kind, max_jobs=draw(U32),
                                    claimant=draw(CLAIMANTS)).SerializeToString()
        return variants(keys.claim(run, kind), base, random.Random(draw(SEEDS)))

    @st.composite
    def lease(draw: Any) -> list[tuple[Any, bytes]]:
        job = draw(any_job)
        if draw(st.integers(0, 7)) == 0:
            base = draw(other_messages)
        else:
            body_job = job if draw(st.booleans()) else draw(any_job)
            token = draw(st.one_of(TOKENS, st.just(held_token)))  # the held grant's token, on any job, name and attempt
            base = pbm.Lease(job_id=body_job, worker_id=draw(LEASE_WORKERS), attempt=draw(ATTEMPTS),
                             grant_token=token).SerializeToString()
        return variants(keys.lease(run, _chunk(job)), base, random.Random(draw(SEEDS)))

    @st.composite
    def result(draw: Any) -> list[tuple[Any, bytes]]:
        rng = random.Random(draw(SEEDS))
        if draw(st.integers(0, 9)) == 0:
            payload = draw(PAYLOADS)
            return [(keys.result(run, held), forged_by_holder(rng, payload).SerializeToString()) for _ in range(VARIANTS)]
        job = draw(result_jobs)
        pick = draw(st.integers(0, 7))
        if pick == 0:
            base = draw(other_messages)
        else:
            base = a_result(draw, job if pick > 1 else draw(any_job)).SerializeToString()
        return variants(keys.result(run, _chunk(job)), base, rng)

    @st.composite
    def batch(draw: Any) -> list[tuple[Any, bytes]]:
        rng = random.Random(draw(SEEDS))
        items = [a_result(draw, draw(result_jobs)) for _ in range(draw(st.integers(0, 5)))]
        if items and draw(st.integers(0, 19)) == 0:  # more results than one batch may hold
            items = (items * (MAX_JOBS_PER_CLAIM + 1))[:rng.randint(MAX_JOBS_PER_CLAIM + 1, 2 * MAX_JOBS_PER_CLAIM)]
        key = keys.result(run, keys.RESULT_BATCH)
        if draw(st.integers(0, 9)) != 0:
            return variants(key, pbm.ResultBatch(results=items).SerializeToString(), rng)
        out = []  # with a forged result of the holder's inside: reordered, never mutated
        for _ in range(VARIANTS):
            mix = [*items, forged_by_holder(rng, b"")]
            rng.shuffle(mix)
            out.append((key, pbm.ResultBatch(results=mix[:rng.randint(1, len(mix))]).SerializeToString()))
        return out

    @st.composite
    def status(draw: Any) -> list[tuple[Any, bytes]]:
        rng = random.Random(draw(SEEDS))
        params = draw(TEXTS).replace("#", "")
        body = draw(st.binary(max_size=64)) if draw(st.booleans()) else json.dumps({"run": run}).encode()
        return [((keys.status(run), params), body)] + [
            ((keys.status(run), rng.choice([params, params + ";x=" + str(rng.random()), "", "=;=;" * rng.randint(1, 40)])), mutate(rng, body))
            for _ in range(VARIANTS - 1)]

    @st.composite
    def store(draw: Any) -> list[tuple[Any, bytes]]:
        rng = random.Random(draw(SEEDS))
        parts = list(draw(STORE_PARTS))
        payload = draw(st.binary(max_size=64))
        out = [(keys.store_read(run, *parts), payload)]
        for _ in range(VARIANTS - 1):
            p = list(parts)
            op = rng.randrange(4)
            if op == 0:
                p.append(rng.choice(STORE_WORDS + ODD_NUMBERS))
            elif op == 1 and len(p) > 1:
                p.pop(rng.randrange(len(p)))
            else:
                i = rng.randrange(len(p))
                p[i] = mutate_chunk(rng, p[i])
            out.append((keys.store_read(run, *p), mutate(rng, payload)))
        return out

    @st.composite
    def asset(draw: Any) -> list[tuple[Any, bytes]]:
        rng = random.Random(draw(SEEDS))
        sha, payload = draw(sha_like), draw(st.binary(max_size=64))
        return [(f"{keys.PREFIX}/{run}/asset/{sha if i == 0 else mutate_chunk(rng, sha)}", payload if i == 0 else mutate(rng, payload))
                for i in range(VARIANTS)]

    return {"claim": claim(), "lease": lease(), "result": result(), "batch": batch(), "status": status(), "store": store(),
            "asset": asset()}


# ------------------------------------------------------------------ what the coordinator must count
def claim_rejections(key: str, data: bytes) -> int:
    if len(data) > MAX_CLAIM_BYTES:
        return 1
    try:
        req = pbm.ClaimRequest.FromString(data)
    except Exception:  # noqa: BLE001
        return 1
    return int(not req.worker_id or not req.worker_id.isprintable() or req.kind != keys.last_segment(key)
               or not MIN_CLAIMANT_BYTES <= len(req.claimant) <= MAX_CLAIMANT_BYTES)


def lease_rejections(key: str, data: bytes, held: pbm.Job) -> int:
    """Every lease is refused and counted but the held grant's own renewal (job, holder, attempt
    and token all its own: a mutation may make one)."""
    if len(data) > MAX_LEASE_BYTES:
        return 1
    try:
        lease = pbm.Lease.FromString(data)
    except Exception:  # noqa: BLE001
        return 1
    own = (lease.job_id, lease.worker_id, lease.attempt, lease.grant_token) == (held.job_id, HOLDER, held.attempt, held.grant_token)
    return int(lease.job_id != keys.last_segment(key) or not own)


def batch_results(data: bytes) -> list[pbm.Result] | None:
    """The results of a batch the coordinator must ack one by one; None: refused as a whole."""
    if len(data) > MAX_RESULT_BYTES:
        return None
    try:
        results = list(pbm.ResultBatch.FromString(data).results)
    except Exception:  # noqa: BLE001
        return None
    return results if 1 <= len(results) <= MAX_JOBS_PER_CLAIM else None


KNOWN_STATUSES = set(pbm.Result.Status.values())


def result_raises(res: pbm.Result, key_job: str, known_jobs: set[str]) -> bool:
    """A refusal the coordinator raises on instead (see test_a_result_with_an_unknown_status_is_refused_and_counted):
    a well-formed failure report, not from the lease holder, whose status is no Status name."""
    return res.job_id == key_job and bool(res.worker_id) and res.job_id in known_jobs and res.status not in KNOWN_STATUSES


def result_rejections(key: str, data: bytes, known_jobs: set[str]) -> tuple[int, int | None]:
    """Refusals a result query must add (no fuzzed result is the lease holder's: every one is
    refused and counted, a batch per result), and where the coordinator raises on one of them
    instead, how many it counts before (else None)."""
    job = keys.last_segment(key)
    if job != keys.RESULT_BATCH:
        if len(data) > MAX_RESULT_BYTES:
            return 1, None
        try:
            res = pbm.Result.FromString(data)
        except Exception:  # noqa: BLE001
            return 1, None
        return 1, (0 if result_raises(res, job, known_jobs) else None)
    results = batch_results(data)
    if results is None:
        return 1, None
    raises = [i for i, r in enumerate(results) if result_raises(r, r.job_id, known_jobs)]
    return len(results), (raises[0] if raises else None)


def store_read_raises(key: str) -> bool:
    """Reads the coordinator answers with an exception instead of an error reply (see
    test_store_reads_of_odd_numbers_get_an_error_reply): a number that str.isdigit() accepts
    but int() does not (superscripts, over 4300 digits) or a scene out of uint32."""
    parts = key.split("/store/read/", 1)[1].split("/")

    def bad(s: str) -> bool:
        try:
            int(s)
        except ValueError:
            return True
        return False

    if len(parts) == 2 and parts[0] == "scene" and parts[1].isdigit():
        return bad(parts[1]) or int(parts[1]) >= 2**32
    return len(parts) == 3 and parts[0] == "sample" and parts[1].isdigit() and parts[2].isdigit() and (bad(parts[1]) or bad(parts[2]))


# ------------------------------------------------------------------ sending
@dataclass
class Sent:
    family: str
    key: str
    payload: bytes
    expect: int  # rejections this message must add to its handler's counters
    raises_after: int | None = None  # a known coordinator bug: it raises after counting this many instead
    replies: list[tuple[bool, bytes]] = field(default_factory=list)
    done: bool = False


class Fuzzer:
    """Queries in flight without waiting on each one (at most WINDOW open), puts with blocking
    congestion control (none dropped); every reply kept for the checks afterwards."""

    def __init__(self, session: zenoh.Session, known_jobs: set[str], held: pbm.Job) -> None:
        self.session = session
        self.known_jobs = known_jobs
        self.held = held
        self.window = threading.Semaphore(WINDOW)
        self.sent: dict[str, list[Sent]] = {f: [] for f in FAMILIES}
        self.invalid_keys = 0

    def query(self, family: str, selector: Any, payload: bytes, expect: int, raises_after: int | None = None,
              timeout_s: float = QUERY_TIMEOUT_S) -> None:
        key, params = selector if isinstance(selector, tuple) else (selector, "")
        rec = Sent(family, key, payload, expect, raises_after)
        self.sent[family].append(rec)

        def on_reply(reply: zenoh.Reply) -> None:
            ok = reply.ok is not None
            rec.replies.append((ok, payload_bytes(reply.ok if ok else reply.err)))

        def on_done() -> None:
            rec.done = True
            self.window.release()

        self.window.acquire()
        try:
            self.session.get(zenoh.Selector(key, params) if params else key, zenoh.handlers.Callback(on_reply, on_done, indirect=False),
                             payload=payload, timeout=timeout_s)
        except Exception:
            self.window.release()
            raise

    def put(self, family: str, key: str, payload: bytes, expect: int) -> None:
        self.sent[family].append(Sent(family, key, payload, expect, done=True))
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def drain(self) -> None:
        for _ in range(WINDOW):
            assert self.window.acquire(timeout=30), "queries still open 30 s after the last was sent"
        for _ in range(WINDOW):
            self.window.release()

    def send(self, family: str, selector: Any, payload: bytes) -> None:
        key, changed = _valid_key(selector[0] if isinstance(selector, tuple) else selector)
        self.invalid_keys += changed
        if family == "lease":
            self.put(family, key, payload, lease_rejections(key, payload, self.held) if reaches(key, "lease") else 0)
            return
        expect, raises_after = 0, None
        if family == "claim" and reaches(key, "claim"):
            expect = claim_rejections(key, payload)
        elif family in ("result", "batch") and reaches(key, "result"):
            expect, raises_after = result_rejections(key, payload, self.known_jobs)
        # a claim, result, status or asset query the coordinator serves is answered exactly once
        # (a store read may be answered by nothing, and waits the short timeout)
        served = family == "status" or (family != "store" and reaches(key, SERVES[family]))
        self.query(family, (key, selector[1]) if isinstance(selector, tuple) else key, payload, expect, raises_after,
                   SERVED_TIMEOUT_S if served else QUERY_TIMEOUT_S)


def reaches(key: str, what: str) -> bool:
    """Whether a key meets the coordinator's `<what>/*` (`store/read/**`) queryable: one chunk
    after it (any number), none of them verbatim (`@...`: zenoh matches no wildcard to those)."""
    rest = key.split(f"/{what}/", 1)[1].split("/")
    return (len(rest) == 1 or what == "store/read") and not any(c.startswith("@") for c in rest)


def wrong_reply(rec: Sent, run: str) -> str | None:
    """What is wrong with the replies to one fuzzed query (None: nothing). zenoh's own "Timeout"
    is not a reply: on a loaded machine the coordinator's reply can come after it."""
    rec = replace(rec, replies=[r for r in rec.replies if r != (False, b"Timeout")])
    oks = [b for ok, b in rec.replies if ok]
    what = SERVES[rec.family]
    if not rec.done:
        return "the query never finished"
    if rec.family != "status" and not reaches(rec.key, what):
        return "a key no queryable serves was answered" if rec.replies else None
    if rec.family == "asset":  # the run's real assets are never asked for
        return "an asset that does not exist was served" if oks or len(rec.replies) > 1 else None
    if rec.family == "store":
        if len(rec.replies) > 1 or (len(rec.replies) != 1 and not store_read_raises(rec.key)):
            return "not exactly one reply (data or an error)"
        return "data for a store read of an empty store" if oks and rec.key != keys.store_read(run, "index") else None
    if len(oks) != 1 or len(rec.replies) != 1:
        return "not exactly one reply"
    if rec.family == "status":
        return None if json.loads(oks[0])["run"] == run else "the status of another run"
    if rec.family == "claim":
        reply = pbm.ClaimReply.FromString(oks[0])
        return f"a fuzzed claim got a job: {reply}" if reply.has_job or reply.more else None
    if rec.family == "result" or batch_results(rec.payload) is None:  # a result's ack, or a batch refused as a whole
        ack = pbm.ResultAck.FromString(oks[0])
        return f"a fuzzed result was accepted: {ack}" if ack.accepted or ack.duplicate or ack.next.has_job else None
    back = pbm.ResultBatchAck.FromString(oks[0])
    if not back.acks and rec.raises_after is not None:  # the known bug: the whole batch gets a "coordinator error" ResultAck
        return "a fuzzed batch was accepted" if pbm.ResultAck.FromString(oks[0]).accepted else None
    if len(back.acks) != rec.expect or any(a.accepted or a.duplicate for a in back.acks) or back.next.has_job:
        return f"a fuzzed batch of {rec.expect} was not refused result by result: {back}"
    return None


def counted(rejected: dict[str, int], family: str) -> int:
    return sum(n for reason, n in rejected.items() if reason.startswith(f"{family}_") and not reason.endswith("_error"))


def _status_over_zenoh(session: zenoh.Session, run: str, timeout_s: float = 2.0) -> tuple[dict[str, Any], float]:
    t0 = time.perf_counter()
    replies = [r for r in session.get(keys.status(run), timeout=timeout_s) if r.ok is not None]
    took = time.perf_counter() - t0
    assert replies, "status did not answer"
    return json.loads(payload_bytes(replies[0].ok)), took


# ------------------------------------------------------------------ the test
def test_fuzzed_messages_on_every_key_are_refused_counted_and_harmless(tmp_path, caplog):
    caplog.set_level(logging.ERROR, logger="factory")  # 50,000 refusal warnings would only cost time; errors are kept
    cfg = load_config(write_config(tmp_path, scenes=2))
    endpoint = free_endpoint()
    t_start = time.perf_counter()
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], lease_s=300.0, max_payload_bytes=MAX_RESULT_BYTES, pipeline=GeneratePipeline(cfg)) as coord, \
            zenoh.open(make_config(mode="client", connect=[endpoint])) as s:
        run = coord.run
        kinds = list(coord.pipeline.kinds)
        job_ids = sorted({f"{k}-{i:06d}" for k in kinds for i in range(cfg.num_scenes)})
        # one job is leased (to a worker no fuzzed message names), so results reach the holder checks
        token = s.liveliness().declare_token(keys.alive(run, "simulate", HOLDER))
        wait_for(lambda: HOLDER in coord.workers, 10, "the holder's liveliness token seen")
        replies = [r for r in s.get(keys.claim(run, "simulate"), timeout=10.0,
                                    payload=pbm.ClaimRequest(worker_id=HOLDER, kind="simulate",
                                                             claimant=HOLDER_CLAIMANT).SerializeToString()) if r.ok is not None]
        held_job = pbm.ClaimReply.FromString(payload_bytes(replies[0].ok)).job
        assert held_job.job_id and held_job.attempt == 1 and len(held_job.grant_token) == 16
        held = held_job.job_id
        assets = sorted(getattr(getattr(coord, "assets", None), "paths", {}) or [])  # served by newer coordinators

        fz = Fuzzer(s, {j for j in job_ids if coord.table.get(j) is not None}, held_job)
        strategies = fuzz_strategies(run, job_ids, kinds, held, assets, held_job.grant_token)

        @settings(derandomize=True, max_examples=PER_KEY // VARIANTS, deadline=None, database=None, phases=[Phase.generate],
                  suppress_health_check=list(HealthCheck), verbosity=Verbosity.quiet)
        @given(cases=st.tuples(*(strategies[f] for f in FAMILIES)))
        def fuzz(cases: tuple[list[tuple[Any, bytes]], ...]) -> None:
            for i in range(VARIANTS):  # the keys interleaved
                for family, messages in zip(FAMILIES, cases):
                    fz.send(family, *messages[i])

        t0 = time.perf_counter()
        fuzz()
        # a few payloads just over each bound, and far over it
        for size in (MAX_CLAIM_BYTES + 1, 2 * MAX_CLAIM_BYTES, 64 * 1024):
            fz.send("claim", keys.claim(run, "simulate"), pbm.ClaimRequest(worker_id="w", kind="simulate").SerializeToString().ljust(size, b"\0"))
        for size in (MAX_LEASE_BYTES + 1, 10_000, 100_000):
            fz.send("lease", keys.lease(run, held), b"\x0a" * size)
        for size in (MAX_RESULT_BYTES + 1, MAX_RESULT_BYTES + 4096):
            big = pbm.Result(job_id=held, worker_id="w", payload=b"\xff" * size).SerializeToString()
            fz.send("result", keys.result(run, held), big)
            fz.send("batch", keys.result(run, keys.RESULT_BATCH), pbm.ResultBatch(results=[pbm.Result.FromString(big)]).SerializeToString())
        for family, key in (("status", (keys.status(run), "")), ("store", keys.store_read(run, "index")),
                            ("asset", f"{keys.PREFIX}/{run}/asset/{'0' * 64}")):
            fz.send(family, key, b"\x0a" * (1024 * 1024))
        fz.drain()
        fuzz_s = time.perf_counter() - t0
        sent = {f: len(v) for f, v in fz.sent.items()}
        print(f"fuzz: {sent} in {fuzz_s:.1f} s ({sum(sent.values()) / fuzz_s:.0f} messages/s), {fz.invalid_keys} invalid keys")
        assert all(n >= PER_KEY for n in sent.values()), sent

        # leases are puts: wait until every one that must be counted is
        want_lease = sum(r.expect for r in fz.sent["lease"])
        wait_for(lambda: counted(coord.stats.rejected, "lease") >= want_lease, 30, f"{want_lease} lease refusals counted")

        # the coordinator is alive and answers at once
        assert coord.stopped is None
        assert all(t.is_alive() for t in coord._threads), [t.name for t in coord._threads if not t.is_alive()]
        report, took = _status_over_zenoh(s, run)
        assert took < 1.0, f"status took {took:.2f} s after the fuzzing"
        assert report["run"] == run and not report["stopped"]

        # a store read that a loaded machine answered only after its short timeout is asked again,
        # alone and with time to answer (store reads count nothing, so asking twice changes no count)
        for rec in fz.sent["store"]:
            if rec.replies and all(r == (False, b"Timeout") for r in rec.replies) and reaches(rec.key, "store/read") and not store_read_raises(rec.key):
                rec.replies = [(r.ok is not None, payload_bytes(r.ok if r.ok is not None else r.err))
                               for r in s.get(rec.key, payload=rec.payload, timeout=SERVED_TIMEOUT_S)]
        # every reply is a refusal of the kind its key serves
        problems = [f"{r.family} {r.key[:120]!r} payload {r.payload[:60]!r} ({len(r.payload)} bytes): {why}; "
                    f"replies {[(ok, b[:80]) for ok, b in r.replies]}"
                    for f in FAMILIES if f != "lease" for r in fz.sent[f] if (why := wrong_reply(r, run))]
        assert not problems, f"{len(problems)} wrong replies:\n" + "\n".join(problems[:20])

        # nothing of a fuzzed message is stored or done
        topics = Counter(m.topic for m in iter_messages(coord.folder, decode=False))
        assert not topics, f"stored from fuzzed messages: {dict(topics)}"
        counts = coord.table.counts()
        assert all(c.get("done", 0) == 0 and c.get("failed", 0) == 0 for c in counts.values()), counts
        assert coord.table.get(held).state == "leased" and coord.table.get(held).worker == HOLDER
        assert coord.stats.images == 0

        # every refusal that reached a handler is counted, once
        rejected = dict(coord.status()["rejected"])
        errors = {k: n for k, n in rejected.items() if k.endswith("_error") and k not in ("store_error", "result_error")}
        assert not errors, f"handlers raised on fuzzed messages: {errors}"
        for family in ("claim", "lease"):
            want = sum(r.expect for r in fz.sent[family])
            assert want > PER_KEY // 2, (family, want)
            assert counted(rejected, family) == want, f"{family}: {counted(rejected, family)} refusals counted, {want} expected"
        results = fz.sent["result"] + fz.sent["batch"]
        want = sum(r.expect for r in results)
        # the refusals the coordinator raises on instead (unknown Status values, a known bug) are
        # counted as result_error, and a batch stops there: a range where it raised, else exact
        raising = [r for r in results if r.raises_after is not None]
        least = want - sum(r.expect - r.raises_after for r in raising)
        assert least <= counted(rejected, "result") <= want, (counted(rejected, "result"), least, want)
        assert rejected.get("result_error", 0) == 0, rejected  # every refusal is one the handlers decide
        assert want >= len(results) > 2 * PER_KEY  # every result query refused and counted, a batch per result
        # an asset refused is an error reply, and counted; zenoh's own "Timeout" (a loaded machine)
        # says only that no reply came in time: the coordinator may have counted that query or not
        replies = [x for r in fz.sent["asset"] for x in r.replies]
        timeouts = sum(1 for x in replies if x == (False, b"Timeout"))
        asset_answers = len(replies) - timeouts
        assert asset_answers <= counted(rejected, "asset") <= asset_answers + timeouts, (counted(rejected, "asset"), asset_answers, timeouts)
        # a store read answers data or an error; the odd numbers it raises on instead are counted as store_error
        raised = sum(1 for r in fz.sent["store"] if reaches(r.key, "store/read") and store_read_raises(r.key))
        assert rejected.get("store_error", 0) == 0, (rejected, raised)  # odd numbers get an error reply
        logged = Counter(r.getMessage().split(":")[0] for r in caplog.records if r.levelno >= logging.ERROR and r.name.startswith("factory"))
        assert set(logged) <= {"error in store callback", "result handling failed"}, logged
        print(f"rejected: {rejected}; known-bug inputs: {len(raising)} results with unknown statuses, {raised} odd store reads")

        # wildcard queries reach several handlers at once: nothing breaks, nothing is stored
        for sel in (f"{keys.PREFIX}/{run}/**", f"{keys.PREFIX}/*/claim/*", f"{keys.PREFIX}/{run}/*/*", f"{keys.PREFIX}/**",
                    f"{keys.PREFIX}/{run}/result/**", f"{keys.PREFIX}/{run}/store/*/index"):
            for payload in (b"", b"\xff\xfe", pbm.Result(job_id="**", worker_id="w").SerializeToString()):
                for r in s.get(sel, payload=payload, timeout=QUERY_TIMEOUT_S):
                    if r.ok is not None and sel.endswith("/result/**"):
                        assert not pbm.ResultAck.FromString(payload_bytes(r.ok)).accepted
        leases_refused = counted(coord.stats.rejected, "lease")
        s.put(f"{keys.PREFIX}/{run}/lease/*", pbm.Lease(job_id="*", worker_id=HOLDER).SerializeToString())
        s.put(f"{keys.PREFIX}/{run}/**", b"\xff")
        # both reach the lease handler (job "*" on key "*": no token; b"\xff": malformed), and are counted
        wait_for(lambda: counted(coord.stats.rejected, "lease") == leases_refused + 2, 10, "the wildcard leases counted")
        assert all(t.is_alive() for t in coord._threads) and coord.stopped is None
        assert _status_over_zenoh(s, run)[1] < 1.0
        assert not list(iter_messages(coord.folder, decode=False))
        assert all(c.get("done", 0) == 0 for c in coord.table.counts().values())

        # and a real worker completes the run, refused nothing
        before = dict(coord.status()["rejected"])
        token.undeclare()
        wait_for(lambda: coord.table.get(held).state != "leased", 10, f"{held} released by its holder")
        worker = spawn_worker(endpoint, "real")
        try:
            assert coord.wait(timeout_s=120), coord.status()
            worker.wait(timeout=30)
        finally:
            if worker.poll() is None:
                worker.kill()
        report = coord.status()
        assert report["rejected"] == before, (before, report["rejected"])
    counts = report["counts"]
    assert counts["simulate"]["done"] == 2 and counts["render"]["done"] == 2 and not report["failures"], report
    got = dataset(tmp_path / "runs" / run)
    assert sorted(k for k in got if k != "states") == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert sorted(got["states"]) == [0, 1]
    print(f"total {time.perf_counter() - t_start:.1f} s")


def test_store_reads_of_odd_numbers_get_an_error_reply(tmp_path):
    cfg = load_config(write_config(tmp_path, scenes=2))
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], pipeline=GeneratePipeline(cfg)) as coord, \
            zenoh.open(make_config(mode="client", connect=[endpoint])) as s:
        run = coord.run
        odd = {"superscript scene": keys.store_read(run, "scene", "\u00b2"), "scene 2**32": keys.store_read(run, "scene", str(2**32)),
               "scene of 5000 digits": keys.store_read(run, "scene", "9" * 5000),
               "superscript sample": keys.store_read(run, "sample", "\u00b2", "0"),
               "view of 5000 digits": keys.store_read(run, "sample", "0", "9" * 5000),
               "scenes to 2**32": keys.store_read(run, "scenes", "0", str(2**32)),
               "scenes from superscript": keys.store_read(run, "scenes", "\u00b2", "1"),
               "scenes to the last uint32": keys.store_read(run, "scenes", "0", str(2**32 - 1)),
               "store/*/index": f"{keys.PREFIX}/{run}/store/*/index"}  # a wildcard for "read": no "/store/read/" in the key
        answers = {what: ["error" if r.err is not None else "data" for r in s.get(key, timeout=2.0)] for what, key in odd.items()}
        assert answers == {what: ["error"] for what in odd}, answers
        assert "store_error" not in coord.stats.rejected, coord.stats.rejected


def test_a_result_with_an_unknown_status_is_refused_and_counted(tmp_path):
    cfg = load_config(write_config(tmp_path, scenes=2))
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], pipeline=GeneratePipeline(cfg)) as coord, \
            zenoh.open(make_config(mode="client", connect=[endpoint])) as s:
        forged = pbm.Result(job_id="simulate-000001", worker_id="mallory", status=7)  # type: ignore[arg-type]
        replies = [r for r in s.get(keys.result(coord.run, forged.job_id), payload=forged.SerializeToString(), timeout=5.0)
                   if r.ok is not None]
        ack = pbm.ResultAck.FromString(payload_bytes(replies[0].ok))
        assert not ack.accepted and not ack.reason.startswith("coordinator error"), ack
        assert dict(coord.stats.rejected) == {"result_malformed": 1}, coord.stats.rejected  # no Status has that value


def test_a_batch_the_coordinator_fails_on_stores_nothing_twice(tmp_path):
    from factory.backends.physics.settle import settle
    from factory.store.messages import scene_to_proto

    cfg = load_config(write_config(tmp_path, scenes=2))
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], lease_s=60.0, pipeline=GeneratePipeline(cfg)) as coord, \
            zenoh.open(make_config(mode="client", connect=[endpoint])) as s:
        run = coord.run

        def ask(key: str, msg: Any) -> bytes:
            replies = [r for r in s.get(key, payload=msg.SerializeToString(), timeout=10.0) if r.ok is not None]
            assert replies, f"no reply on {key}"
            return payload_bytes(replies[0].ok)

        token = s.liveliness().declare_token(keys.alive(run, "simulate", "a"))
        wait_for(lambda: "a" in coord.workers, 5, "liveliness token seen")
        job = pbm.ClaimReply.FromString(ask(keys.claim(run, "simulate"), pbm.ClaimRequest(worker_id="a", kind="simulate",
                                                                                          claimant=b"a" * 32))).job
        good = pbm.Result(job_id=job.job_id, worker_id="a", attempt=job.attempt, grant_token=job.grant_token,
                          payload=scene_to_proto(settle(cfg, job.index), seed=cfg.seed).SerializeToString())
        forged = pbm.Result(job_id="simulate-000001", worker_id="mallory", status=7)  # type: ignore[arg-type]
        ask(keys.result(run, keys.RESULT_BATCH), pbm.ResultBatch(results=[good, forged]))
        if coord.table.get(job.job_id).state != "done":  # not acked: the worker sends its result again
            assert pbm.ResultAck.FromString(ask(keys.result(run, job.job_id), good)).accepted
        token.undeclare()
    stored = [m.message.job_id for m in iter_messages(tmp_path / "runs" / run, {"/provenance"})]
    assert stored == [job.job_id], f"stored {stored}"
