"""The coordinator: job table + zenoh endpoints + MCAP store, wired together.

- `core.Coordinator`: builds the services below over one job table and one shard writer,
  recovers the run folder, opens the zenoh session, declares the keys, starts the threads
  (claims, results, reaper, one per store-read queue), closes it all;
- `claims.ClaimService`: claim/<kind> (redelivery first, then queued jobs in index order);
- `results.ResultService`: result/<job_id> and result/_batch (checks, store writes, group
  commit with one fsync per batch, acks carrying the next jobs);
- `liveness.LivenessService`: lease heartbeats, liveliness tokens, the reaper;
- `status.StatusService`: the status object (queryable and events/progress);
- `store_service.StoreReadService`: store/read/... of this run and of `serve_runs`;
- `assets.AssetHandler`: asset/<sha256> (the files, from `factory.queue.blobs`);
- `admin.AdminService`: admin/cancel (the admin role ends a run: unfinished jobs fail with the reason);
- `recovery`: at start, the same configuration, repaired shards, reconciled jobs;
- `common`: wire limits, `CoordinatorStats`, refusals, the stop switch.
"""

from factory.coordinator.common import (
    MAX_CLAIM_BYTES,
    MAX_JOBS_PER_CLAIM,
    MAX_LEASE_BYTES,
    MAX_PAYLOAD_BYTES,
    CoordinatorStats,
)
from factory.coordinator.core import Coordinator

__all__ = ["MAX_CLAIM_BYTES", "MAX_JOBS_PER_CLAIM", "MAX_LEASE_BYTES", "MAX_PAYLOAD_BYTES", "Coordinator", "CoordinatorStats"]
