//! h2r-tests: workspace-level integration tests (in `tests/`), exercising the crates together.
