//! The ranks of a data-parallel training run: which rank this process is, and the sums over all
//! ranks that keep their optimisers in step (gradients, losses, validation counts, the stop flag).
//!
//! The training loop only talks to [`Collective`]; one process is [`Alone`], and `gidseg train`
//! under `mpirun` (the `mpi` feature of the `gidseg` crate) passes an MPI communicator.

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};
use std::sync::{Arc, Barrier, Mutex};

/// The ranks of a training run. Every rank calls the same sums in the same order.
pub trait Collective {
    /// This process's rank, 0-based; rank 0 writes checkpoints and logs.
    fn rank(&self) -> usize;
    /// How many ranks train together.
    fn size(&self) -> usize;
    /// Replaces `buf` on every rank with the element-wise sum of every rank's `buf`.
    fn sum_f32(&self, buf: &mut [f32]);
    /// As [`Collective::sum_f32`], in f64 (losses, counts).
    fn sum_f64(&self, buf: &mut [f64]);
}

/// A run of one process.
#[derive(Debug, Clone, Copy, Default)]
pub struct Alone;

impl Collective for Alone {
    fn rank(&self) -> usize {
        0
    }

    fn size(&self) -> usize {
        1
    }

    fn sum_f32(&self, _buf: &mut [f32]) {}

    fn sum_f64(&self, _buf: &mut [f64]) {}
}

/// Whether `position` (a sample of a batch, a validation scan) is this rank's: round robin.
pub fn holds(c: &dyn Collective, position: usize) -> bool {
    position % c.size() == c.rank()
}

/// Sums the gradients of `vars` over the ranks. A rank may hold no gradient for a variable (it had
/// no sample, or the variable took no part); the sum then has a gradient exactly where at least
/// one rank has one, so the optimiser skips the same variables as one process would.
pub fn sum_gradients(
    c: &dyn Collective,
    vars: &[(String, Var)],
    grads: Option<GradStore>,
) -> Result<Option<GradStore>> {
    if c.size() == 1 {
        return Ok(grads);
    }
    // One buffer: each variable's flattened gradient (zeros where absent), then a presence count
    // a variable.
    let mut buf = Vec::new();
    let mut present = Vec::with_capacity(vars.len());
    for (_, var) in vars {
        match grads.as_ref().and_then(|g| g.get(var.as_tensor())) {
            Some(g) => {
                buf.extend(g.flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?);
                present.push(1.0);
            }
            None => {
                buf.extend(std::iter::repeat_n(0f32, var.elem_count()));
                present.push(0.0);
            }
        }
    }
    buf.extend(present);
    c.sum_f32(&mut buf);
    let (values, present) = buf.split_at(buf.len() - vars.len());
    if present.iter().all(|&p| p == 0.0) {
        return Ok(None);
    }
    let mut out = GradStore::default();
    let mut at = 0;
    for ((_, var), &p) in vars.iter().zip(present) {
        let n = var.elem_count();
        if p > 0.0 {
            let g = Tensor::from_slice(&values[at..at + n], var.shape(), var.device())?.to_dtype(var.dtype())?;
            out.insert(var.as_tensor(), g);
        }
        at += n;
    }
    Ok(Some(out))
}

/// Ranks as threads of one process, summing through shared memory: the semantics of an MPI
/// all-reduce (every rank gets the same sum, in rank order; the calls meet in order), without MPI.
/// What the tests of the data-parallel step check it against one process with.
pub struct ThreadRanks {
    rank: usize,
    size: usize,
    slots: Arc<Mutex<Vec<Vec<f64>>>>,
    barrier: Arc<Barrier>,
}

impl ThreadRanks {
    /// `size` ranks, one for each thread that trains.
    pub fn group(size: usize) -> Vec<ThreadRanks> {
        let slots = Arc::new(Mutex::new(vec![Vec::new(); size]));
        let barrier = Arc::new(Barrier::new(size));
        (0..size).map(|rank| ThreadRanks { rank, size, slots: slots.clone(), barrier: barrier.clone() }).collect()
    }

    fn sum(&self, buf: &mut [f64]) {
        self.slots.lock().expect("rank slots")[self.rank] = buf.to_vec();
        self.barrier.wait();
        {
            let slots = self.slots.lock().expect("rank slots");
            for (i, b) in buf.iter_mut().enumerate() {
                // Summed in rank order, as on every rank.
                *b = slots.iter().map(|s| s[i]).sum();
            }
        }
        self.barrier.wait();
    }
}

impl Collective for ThreadRanks {
    fn rank(&self) -> usize {
        self.rank
    }

    fn size(&self) -> usize {
        self.size
    }

    fn sum_f32(&self, buf: &mut [f32]) {
        let mut b: Vec<f64> = buf.iter().map(|&v| v as f64).collect();
        self.sum(&mut b);
        for (o, v) in buf.iter_mut().zip(b) {
            *o = v as f32;
        }
    }

    fn sum_f64(&self, buf: &mut [f64]) {
        self.sum(buf);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gradients_sum_where_any_rank_has_one() {
        let dev = candle_core::Device::Cpu;
        let vars: Vec<(String, Var)> = (0..3)
            .map(|i| {
                (
                    format!("w{i}"),
                    Var::from_tensor(&Tensor::zeros((2, 2), candle_core::DType::F32, &dev).unwrap()).unwrap(),
                )
            })
            .collect();
        let group = ThreadRanks::group(2);
        let dev = &dev;
        let results: Vec<Option<Vec<Option<Vec<f32>>>>> = std::thread::scope(|s| {
            let handles: Vec<_> = group
                .iter()
                .map(|c| {
                    let vars = &vars;
                    s.spawn(move || {
                        let mut g = GradStore::default();
                        // Rank 0 has w0 and w1, rank 1 only w1; nobody has w2.
                        for (i, (_, v)) in vars.iter().enumerate().take(2) {
                            if i == 0 && c.rank() == 1 {
                                continue;
                            }
                            let val = (c.rank() * 10 + i + 1) as f32;
                            g.insert(v.as_tensor(), Tensor::full(val, (2, 2), dev).unwrap());
                        }
                        let out = sum_gradients(c, vars, Some(g)).unwrap()?;
                        Some(
                            vars.iter()
                                .map(|(_, v)| {
                                    out.get(v.as_tensor()).map(|t| t.flatten_all().unwrap().to_vec1().unwrap())
                                })
                                .collect(),
                        )
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for r in &results {
            assert_eq!(r, &Some(vec![Some(vec![1.0; 4]), Some(vec![2.0 + 12.0; 4]), None]));
        }
        // No rank with a gradient: none.
        assert!(sum_gradients(&Alone, &vars, None).unwrap().is_none());
    }
}
