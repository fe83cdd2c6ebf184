//! The ranks `gidseg train` trains with: this process alone, or, launched by `mpirun` in a build
//! with the `mpi` feature, the MPI world (each batch split over the ranks, gradients summed).

use anyhow::{Result, bail};
use gidseg_model::collective::{Alone, Collective};

/// The environment variables by which MPI launchers give a process its world's size
/// (Open MPI; MPICH / Intel MPI through PMI; MPICH's Hydra).
const SIZE_VARS: [&str; 3] = ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "MPI_LOCALNRANKS"];
/// And the number of ranks on this machine (Open MPI; MPICH's Hydra).
const LOCAL_SIZE_VARS: [&str; 2] = ["OMPI_COMM_WORLD_LOCAL_SIZE", "MPI_LOCALNRANKS"];

fn first_number(vars: &[&str]) -> Option<usize> {
    vars.iter().find_map(|v| std::env::var(v).ok()?.trim().parse().ok())
}

/// How many ranks the launcher started, where an MPI launcher started this process.
pub fn launched_size() -> Option<usize> {
    first_number(&SIZE_VARS)
}

/// Threads for one rank where the caller gave none and several ranks share this machine: its
/// cores divided among them (so that R ranks do not each start a thread a core).
pub fn default_threads() -> Option<usize> {
    let local = first_number(&LOCAL_SIZE_VARS).filter(|&n| n > 1)?;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    Some((cores / local).max(1))
}

/// The ranks of this run: the MPI world where a launcher started several, else this process.
pub fn ranks() -> Result<Box<dyn Collective>> {
    match launched_size() {
        Some(n) if n > 1 => mpi_world(n),
        _ => Ok(Box::new(Alone)),
    }
}

#[cfg(not(feature = "mpi"))]
fn mpi_world(n: usize) -> Result<Box<dyn Collective>> {
    bail!(
        "started as one of {n} MPI ranks, but this gidseg was built without the `mpi` feature, so each rank \
         would train alone; build it with `cargo build --release --features mpi` (Debian: apt install \
         libopenmpi-dev openmpi-bin libclang-dev)"
    )
}

#[cfg(feature = "mpi")]
fn mpi_world(n: usize) -> Result<Box<dyn Collective>> {
    use mpi::traits::Communicator;
    let Some(universe) = mpi::initialize() else { bail!("MPI is initialised already in this process") };
    let world = universe.world();
    if world.size() as usize != n {
        bail!("the launcher announced {n} ranks, MPI's world holds {}", world.size());
    }
    Ok(Box::new(MpiRanks { _universe: universe, world }))
}

/// The MPI world as [`Collective`]. A sum is a reduction onto rank 0 and a broadcast of its
/// result, not an all-reduce: MPI lets an all-reduce of floats round differently on different
/// ranks, and the ranks' parameters must stay equal bit for bit.
#[cfg(feature = "mpi")]
struct MpiRanks {
    /// Finalises MPI when dropped, after the world is no longer used.
    _universe: mpi::environment::Universe,
    world: mpi::topology::SimpleCommunicator,
}

#[cfg(feature = "mpi")]
impl MpiRanks {
    fn sum<T: mpi::datatype::Equivalence + Clone>(&self, buf: &mut [T]) {
        use mpi::collective::SystemOperation;
        use mpi::traits::{Communicator, Root};
        let root = self.world.process_at_rank(0);
        let send = buf.to_vec();
        if self.world.rank() == 0 {
            root.reduce_into_root(&send[..], buf, SystemOperation::sum());
        } else {
            root.reduce_into(&send[..], SystemOperation::sum());
        }
        root.broadcast_into(buf);
    }
}

#[cfg(feature = "mpi")]
impl Collective for MpiRanks {
    fn rank(&self) -> usize {
        use mpi::traits::Communicator;
        self.world.rank() as usize
    }

    fn size(&self) -> usize {
        use mpi::traits::Communicator;
        self.world.size() as usize
    }

    fn sum_f32(&self, buf: &mut [f32]) {
        self.sum(buf)
    }

    fn sum_f64(&self, buf: &mut [f64]) {
        self.sum(buf)
    }
}
