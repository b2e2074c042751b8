"""matmap.v1: the generated gRPC contract (protos/matmap/v1/*.proto, `make protos`:
python -m matmap.devkit.protogen) and the metadata keys of the contract."""

# A consistent-hash balancer routes every mapping call on this header; the client sets it, the
# server checks it against the request's session_id.
SESSION_HEADER = "x-matmap-session"
