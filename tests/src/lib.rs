//! End-to-end tests across processes live in `tests/`.
