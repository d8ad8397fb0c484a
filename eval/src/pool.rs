//! An ordered worker pool: jobs `range` handed to `workers` threads, each with its own state (a
//! policy, an environment), and every result delivered in job order however the threads interleave
//! — so what a run writes never depends on the worker count. rayon has no streaming in-order
//! collect; this is that, with the first error stopping the hand-out (running jobs finish).

use std::collections::BTreeMap;
use std::ops::Range;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;

use anyhow::Result;

/// Runs `work(state, k)` for every `k` in `range` on `workers` threads (each makes its state with
/// `make_worker` first) and calls `on_result(k, result)` in order of `k`. Returns the first error
/// of `make_worker`, `work` or `on_result`; jobs not yet handed out then never start.
pub fn run_ordered<W, T: Send>(
    range: Range<usize>,
    workers: usize,
    make_worker: impl Fn() -> Result<W> + Sync,
    work: impl Fn(&mut W, usize) -> Result<T> + Sync,
    mut on_result: impl FnMut(usize, T) -> Result<()>,
) -> Result<()> {
    if range.is_empty() {
        return Ok(());
    }
    let end = range.end;
    let next = AtomicUsize::new(range.start);
    let (tx, rx) = mpsc::channel::<Result<(usize, T)>>();
    let (make_worker, work, next) = (&make_worker, &work, &next);
    std::thread::scope(|scope| -> Result<()> {
        for _ in 0..workers.clamp(1, range.len()) {
            let tx = tx.clone();
            scope.spawn(move || {
                let mut state = match make_worker() {
                    Ok(s) => s,
                    Err(e) => {
                        let _ = tx.send(Err(e));
                        return;
                    }
                };
                loop {
                    let k = next.fetch_add(1, Ordering::SeqCst);
                    if k >= end {
                        break;
                    }
                    let msg = work(&mut state, k).map(|t| (k, t));
                    if tx.send(msg).is_err() {
                        break;
                    }
                }
            });
        }
        drop(tx);
        let mut pending: BTreeMap<usize, T> = BTreeMap::new();
        let mut next_to_deliver = range.start;
        for msg in rx.iter() {
            let delivered = msg.and_then(|(k, t)| {
                pending.insert(k, t);
                while let Some(t) = pending.remove(&next_to_deliver) {
                    on_result(next_to_deliver, t)?;
                    next_to_deliver += 1;
                }
                Ok(())
            });
            if let Err(e) = delivered {
                // Stop handing out work; the other workers finish their current job.
                next.store(usize::MAX / 2, Ordering::SeqCst);
                return Err(e);
            }
        }
        Ok(())
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn results_arrive_in_job_order_for_any_worker_count() {
        for workers in [1, 2, 3, 8] {
            let mut got = Vec::new();
            run_ordered(
                2..40,
                workers,
                || Ok(0u64),
                |count, k| {
                    *count += 1;
                    // Later jobs finish sooner: the threads' results arrive out of order.
                    std::thread::sleep(std::time::Duration::from_micros(((40 - k) * 50) as u64));
                    Ok(k * k)
                },
                |k, v| {
                    got.push((k, v));
                    Ok(())
                },
            )
            .unwrap();
            assert_eq!(got, (2..40).map(|k| (k, k * k)).collect::<Vec<_>>(), "{workers} workers");
        }
    }

    #[test]
    fn the_first_error_stops_the_hand_out() {
        let started = AtomicUsize::new(0);
        let mut delivered = Vec::new();
        let e = run_ordered(
            0..1000,
            2,
            || Ok(()),
            |(), k| {
                started.fetch_add(1, Ordering::SeqCst);
                std::thread::sleep(std::time::Duration::from_millis(1));
                if k == 5 {
                    anyhow::bail!("job 5 failed");
                }
                Ok(k)
            },
            |k, _| {
                delivered.push(k);
                Ok(())
            },
        )
        .unwrap_err();
        assert_eq!(e.to_string(), "job 5 failed");
        assert!(delivered.iter().all(|k| *k < 5));
        assert!(started.load(Ordering::SeqCst) < 1000, "the rest never started");
        let e = run_ordered(0..3, 2, || -> Result<()> { anyhow::bail!("no renderer") }, |(), k| Ok(k), |_, _| Ok(()));
        assert_eq!(e.unwrap_err().to_string(), "no renderer");
    }
}
