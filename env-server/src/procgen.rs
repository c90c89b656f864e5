//! Procedural house generation (being written).
