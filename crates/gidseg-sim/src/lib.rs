//! Procedural, labelled LiDAR sequences written in the SemanticKITTI layout.
