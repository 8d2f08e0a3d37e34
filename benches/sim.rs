//! Simulator observation throughput (filled in below once the camera code lands).
fn main() {}
