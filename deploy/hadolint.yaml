# hadolint for deploy/Dockerfile*: fail on warnings and errors (DL3008 unpinned apt packages among
# them). Info-level style hints stay visible but do not fail: DL3059 (consecutive RUN) is the
# builder's separate pip steps, kept apart so each caches on its own inputs.
failure-threshold: warning
