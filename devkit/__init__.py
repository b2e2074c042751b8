"""Tools outside the runtime: demo, benchmarks, synthetic scenes, renderers, codegen, the
client-side commands (`segment`, `map`). Needs the devkit extra; the runtime never imports it."""
