//! The `layer_norm` kernel family (see DESIGN.md §2 for the pairing of files by name).
