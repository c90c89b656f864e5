//! Episodes, goals and rewards (being written).
