"""The job queue: the jobs table, zenoh keys and sessions, content-addressed blobs, security (TLS, credentials, ACL), refusal counting and the worker loop."""
