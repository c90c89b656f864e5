//! The EnvService transport edge (being written).
