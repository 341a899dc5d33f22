//! Multi-process integration tests of DVAC-rs: the files in `tests/` start the real binaries.
