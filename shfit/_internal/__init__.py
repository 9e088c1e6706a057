"""Private helpers shared by every layer (docs/design.md, "Module map"): the one chunked
map, argument checks, constants and timing. Nothing here is public API; the public
layers import from it, tests and benchmarks do not."""
