"""Bench-only diagnostics: stage traces, start-up timelines, the bytecode cache location."""
