//! An op-level profile of forward and backward passes, for speed work (`examples/profile_step.rs`).
//!
//! Off unless [`enable`] was called (one relaxed atomic load per op when off). When on, every op
//! that passes its output through `autograd::record` (every differentiable op, whether or not an
//! input needs a gradient) is charged, in its forward phase, the wall time since the previous
//! such op on the same thread (or since [`mark`]): ops compute their output and then record, so on
//! a thread that runs nothing but ops this is the op's own time, its threads' work included. Ops
//! without a gradient (FPS, KNN, gathers by index) are not seen: their time goes to the next op
//! that records, as does time between ops outside any (data preparation) unless the caller calls
//! [`mark`] first. The backward engine times each node's closure exactly.

use std::cell::Cell;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

static ON: AtomicBool = AtomicBool::new(false);
static BY_SHAPE: AtomicBool = AtomicBool::new(false);
type Key = (&'static str, String, Phase);
static TABLE: Mutex<Option<HashMap<Key, (u64, Duration)>>> = Mutex::new(None);

thread_local! {
    static LAST: Cell<Option<Instant>> = const { Cell::new(None) };
    /// Set while this thread runs a backward closure, whose inner ops are its own time.
    static IN_BACKWARD: Cell<bool> = const { Cell::new(false) };
}

/// Which pass a sample belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Phase {
    Forward,
    Backward,
}

/// One row of [`take`]: an op, a phase, how many times it ran and for how long in total.
#[derive(Clone, Debug)]
pub struct Row {
    pub op: &'static str,
    /// The inputs' shapes when collecting [`by_shape`], else empty.
    pub shapes: String,
    pub phase: Phase,
    pub calls: u64,
    pub total: Duration,
}

/// Starts collecting (and clears what was collected); with `by_shape`, one row per op and
/// input shapes instead of one per op.
pub fn enable(by_shape: bool) {
    *TABLE.lock().unwrap() = Some(HashMap::new());
    BY_SHAPE.store(by_shape, Ordering::Relaxed);
    ON.store(true, Ordering::Relaxed);
    mark();
}

/// Stops collecting.
pub fn disable() {
    ON.store(false, Ordering::Relaxed);
}

/// Whether the profile is collecting.
pub fn enabled() -> bool {
    ON.load(Ordering::Relaxed)
}

/// Starts the next forward interval on this thread now (call it before the first op of a pass).
pub fn mark() {
    LAST.with(|l| l.set(Some(Instant::now())));
}

/// The shapes key of `inputs` when collecting by shape.
fn shapes<'a>(inputs: impl IntoIterator<Item = &'a crate::Tensor>) -> String {
    if !BY_SHAPE.load(Ordering::Relaxed) {
        return String::new();
    }
    inputs.into_iter().map(|t| format!("{:?}", t.shape())).collect::<Vec<_>>().join(" ")
}

fn add(op: &'static str, shapes: String, phase: Phase, dt: Duration) {
    if let Some(t) = TABLE.lock().unwrap().as_mut() {
        let e = t.entry((op, shapes, phase)).or_insert((0, Duration::ZERO));
        e.0 += 1;
        e.1 += dt;
    }
}

/// Called by `record`: charges `op` the time since the previous op on this thread.
pub(crate) fn forward_done(op: &'static str, inputs: &[&crate::Tensor]) {
    if !enabled() || IN_BACKWARD.with(|b| b.get()) {
        return;
    }
    let now = Instant::now();
    let prev = LAST.with(|l| l.replace(Some(now)));
    if let Some(prev) = prev {
        add(op, shapes(inputs.iter().copied()), Phase::Forward, now - prev);
    }
}

/// Runs one backward closure (or gradient sum) `f` of `op` over `inputs`, timing it when the
/// profile is on; the ops it calls are not charged a forward time of their own.
pub(crate) fn backward<R>(op: &'static str, inputs: &[crate::Tensor], f: impl FnOnce() -> R) -> R {
    if !enabled() {
        return f();
    }
    let prev = IN_BACKWARD.with(|b| b.replace(true));
    let t0 = Instant::now();
    let r = f();
    add(op, shapes(inputs), Phase::Backward, t0.elapsed());
    IN_BACKWARD.with(|b| b.set(prev));
    // The next forward op starts counting now, not at the last op before the backward pass.
    mark();
    r
}

/// The rows collected since [`enable`], longest first; the table is cleared.
pub fn take() -> Vec<Row> {
    let map = TABLE.lock().unwrap().as_mut().map(std::mem::take).unwrap_or_default();
    let mut rows: Vec<Row> = map.into_iter().map(|((op, shapes, phase), (calls, total))| Row { op, shapes, phase, calls, total }).collect();
    rows.sort_by(|a, b| b.total.cmp(&a.total).then(a.op.cmp(b.op)).then(a.phase.cmp(&b.phase)));
    rows
}

/// A Markdown table of `rows` with each row's share of `whole` (the measured wall time) and the
/// time no op accounts for.
pub fn markdown(rows: &[Row], whole: Duration, per: u64) -> String {
    let per = per.max(1) as f64;
    let w = whole.as_secs_f64().max(1e-12);
    // The inputs column only when collected by shape.
    let shaped = rows.iter().any(|r| !r.shapes.is_empty());
    let mut s = String::from(if shaped {
        "| op | inputs | pass | calls | ms per step | share |\n| --- | --- | --- | ---: | ---: | ---: |\n"
    } else {
        "| op | pass | calls | ms per step | share |\n| --- | --- | ---: | ---: | ---: |\n"
    });
    let mut seen = 0.0;
    for r in rows {
        let t = r.total.as_secs_f64();
        seen += t;
        let pass = if r.phase == Phase::Forward { "fwd" } else { "bwd" };
        let op = if shaped { format!("{} | {}", r.op, r.shapes) } else { r.op.to_string() };
        s += &format!("| {op} | {pass} | {:.0} | {:.2} | {:.1}% |\n", r.calls as f64 / per, 1e3 * t / per, 100.0 * t / w);
    }
    let rest = (w - seen).max(0.0);
    let blank = if shaped { " |" } else { "" };
    s += &format!("| (not in an op) |{blank} | | {:.2} | {:.1}% |\n", 1e3 * rest / per, 100.0 * rest / w);
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::elementwise as ew;
    use crate::{autograd, Device, Tensor};

    #[test]
    fn profile_counts_each_recorded_op_in_both_passes() {
        let x = Tensor::from_vec(vec![1.0, 2.0, 3.0], &[3], Device::Cpu).unwrap();
        x.set_requires_grad(true);
        enable(false);
        let y = ew::square(&x).unwrap();
        let z = ew::sum_to_shape(&y, &[1]).unwrap();
        autograd::backward(&z).unwrap();
        disable();
        let rows = take();
        // Other tests may run ops on other threads while this one profiles; look for ours.
        for (op, phase) in [(y.node().unwrap().op, Phase::Forward), (y.node().unwrap().op, Phase::Backward), (z.node().unwrap().op, Phase::Backward)] {
            let r = rows.iter().find(|r| r.op == op && r.phase == phase).unwrap_or_else(|| panic!("no row for {op} {phase:?} in {rows:?}"));
            assert!(r.calls >= 1);
        }
        let md = markdown(&rows, Duration::from_millis(10), 1);
        assert!(md.contains("| (not in an op) |"), "{md}");
        // (Whether `take` leaves the table empty cannot be asserted here: the library's other
        // tests run ops on other threads of this process while the profile is on.)
        enable(true);
        let _ = ew::square(&x).unwrap();
        disable();
        let rows = take();
        assert!(rows.iter().any(|r| r.shapes == "[3]" && r.phase == Phase::Forward), "{rows:?}");
    }
}
