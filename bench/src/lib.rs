//! Benchmarks of matchingd.
