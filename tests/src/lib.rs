//! System tests are in `cli.rs`.
