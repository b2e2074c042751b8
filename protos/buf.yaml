# buf (https://buf.build) configuration of the matmap contract; tests/test_buf.py runs
# `buf lint` and `buf breaking --against v1-release.binpb` in `make test`.
version: v2
lint:
  use:
    - STANDARD
  # No file-wide exceptions. The few v1.0 names that STANDARD dislikes are kept on purpose and
  # each is excused where it stands, with a `// buf:lint:ignore RULE` comment and the reason:
  # - SERVICE_SUFFIX (Mapping, Segmentation): the service name is the path of every call
  #   (/matmap.v1.Mapping/IntegrateFrame); renaming it breaks every deployed client and route.
  # - RPC_REQUEST_RESPONSE_UNIQUE / RPC_REQUEST_STANDARD_NAME / RPC_RESPONSE_STANDARD_NAME on
  #   the v1.0 RPCs: the shared messages (SessionInfo, IntegrateFrameRequest, SegmentRequest,
  #   ...) are the generated types every client codes against; RPCs added later use the
  #   standard Request/Response names.
  # - ENUM_NO_ALLOW_ALIAS + ENUM_VALUE_PREFIX on the v1.0 enum value names: values now carry
  #   the prefixed names (ENCODING_RGB8, POSE_SOURCE_CLIENT, ...) and the v1.0 names stay as
  #   deprecated aliases, so old code, JSON clients and saved session configs keep working.
breaking:
  use:
    - FILE
  # v1-release.binpb: `buf build -o v1-release.binpb` of protos/ at 7941ab7, the v1 contract as
  # released before issue 15. Replace it (and say so in the commit) only when cutting a release.
