//! Geometry between raw scans and the network: accumulation, voxel grids, neighbours, descriptors.
