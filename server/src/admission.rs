//! Whose batch the training hub takes when its queue has room: the worker
//! that has waited longest. Sans-IO: the hub passes each batch's sender, the
//! queue's free slots and the time.
//!
//! The hub's ingest queue is bounded. A worker told "busy" sleeps the retry
//! delay it was given and sends the same batch again. Without an order the
//! freed slot goes to whichever send lands first, and that is most often the
//! worker just acknowledged, whose next batch follows at once: a worker that
//! joined a run late was deferred 51 times in a row while another's batches
//! went in, and the run ended before it had sent its 64 transitions.
//!
//! The rules (each with its test below):
//! 1. A deferred worker joins the waiting line at the time of its first
//!    deferral; sending again keeps its place.
//! 2. A worker is admitted only when fewer workers are waiting ahead of it
//!    than the queue has free slots: each free slot is kept for the earliest
//!    waiters. A worker not in the line (a new batch) stands behind all of
//!    them; equal times are ordered by name.
//! 3. An admitted worker leaves the line once its batch is queued
//!    ([`Admission::taken`]); until then it holds its place, so of two sends
//!    admitted for one slot the one that finds it taken keeps its place.
//!    Its next batch queues anew.
//! 4. A waiter not heard from for `stale` loses its place (a worker that
//!    died or gave up keeps a slot free at most that long).
//! 5. The line holds at most `max_waiting` workers; a worker beyond them is
//!    deferred without a place, so a flood of names cannot grow memory.

use std::collections::HashMap;
use std::time::{Duration, Instant};

/// What a batch offered to the queue gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Turn {
    /// Take it (the queue has a slot for it).
    Admit,
    /// Tell the worker to send it again after the retry delay.
    Defer,
}

#[derive(Debug, Clone, Copy)]
struct Waiter {
    /// Its first deferral since it last left the line.
    since: Instant,
    /// Its latest send.
    seen: Instant,
}

/// The waiting line of the workers a full queue deferred.
#[derive(Debug)]
pub struct Admission {
    waiting: HashMap<String, Waiter>,
    stale: Duration,
    max_waiting: usize,
}

impl Admission {
    pub fn new(stale: Duration, max_waiting: usize) -> Admission {
        Admission {
            waiting: HashMap::new(),
            stale,
            max_waiting,
        }
    }

    /// The line for a hub telling workers to retry after `retry`: a waiter
    /// keeps its place through ten missed retries (at least a second; a
    /// loaded link delays sends), and up to 1024 workers wait in order.
    pub fn for_retry(retry: Duration) -> Admission {
        Admission::new((retry * 10).max(Duration::from_secs(1)), 1024)
    }

    /// A batch from `worker` at `now`, with `free` slots left in the queue.
    /// A caller that admits a batch and then finds the queue full after all
    /// (another was queued in between) offers it again with `free = 0`: a
    /// worker in the line keeps its place, one not in it joins.
    pub fn offer(&mut self, worker: &str, free: usize, now: Instant) -> Turn {
        let stale = self.stale;
        self.waiting
            .retain(|_, w| now.saturating_duration_since(w.seen) < stale);
        let mine = self.waiting.get(worker).map(|w| w.since);
        let ahead = self
            .waiting
            .iter()
            .filter(|(name, w)| {
                name.as_str() != worker
                    && mine.is_none_or(|m| (w.since, name.as_str()) < (m, worker))
            })
            .count();
        if free > ahead {
            // Heard from: an admitted send slow to reach the queue keeps
            // its place should it find the slot taken.
            if let Some(w) = self.waiting.get_mut(worker) {
                w.seen = now;
            }
            return Turn::Admit;
        }
        let room = self.waiting.len() < self.max_waiting;
        match self.waiting.get_mut(worker) {
            Some(w) => w.seen = now,
            None if room => {
                self.waiting.insert(
                    worker.to_string(),
                    Waiter {
                        since: now,
                        seen: now,
                    },
                );
            }
            None => {}
        }
        Turn::Defer
    }

    /// `worker`'s batch was queued (or answered otherwise than "busy"): it
    /// leaves the line.
    pub fn taken(&mut self, worker: &str) {
        self.waiting.remove(worker);
    }

    /// Workers in the line.
    pub fn waiting(&self) -> usize {
        self.waiting.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(t0: Instant, n: u64) -> Instant {
        t0 + Duration::from_millis(n)
    }

    /// An offer, and for an admitted batch its queueing (as the hub does).
    fn send(a: &mut Admission, worker: &str, free: usize, now: Instant) -> Turn {
        let turn = a.offer(worker, free, now);
        if turn == Turn::Admit {
            a.taken(worker);
        }
        turn
    }

    #[test]
    fn an_empty_line_admits_while_the_queue_has_room() {
        let mut a = Admission::new(Duration::from_secs(1), 8);
        let t0 = Instant::now();
        assert_eq!(send(&mut a, "wa", 2, t0), Turn::Admit);
        assert_eq!(send(&mut a, "wb", 1, t0), Turn::Admit);
        assert_eq!(send(&mut a, "wa", 0, t0), Turn::Defer);
        assert_eq!(a.waiting(), 1);
    }

    /// Rules 1 and 2: the first deferred is the first admitted, whoever sends
    /// first when a slot frees; a new batch waits behind the line.
    #[test]
    fn a_free_slot_goes_to_the_longest_waiting() {
        let mut a = Admission::new(Duration::from_secs(1), 8);
        let t0 = Instant::now();
        assert_eq!(send(&mut a, "late", 0, ms(t0, 0)), Turn::Defer);
        assert_eq!(send(&mut a, "fast", 0, ms(t0, 10)), Turn::Defer);
        // Resending keeps the place it had.
        assert_eq!(send(&mut a, "late", 0, ms(t0, 100)), Turn::Defer);
        // A slot frees; the later waiter and a worker not in the line send
        // first, and are told to wait.
        assert_eq!(send(&mut a, "fast", 1, ms(t0, 110)), Turn::Defer);
        assert_eq!(send(&mut a, "new", 1, ms(t0, 115)), Turn::Defer);
        assert_eq!(send(&mut a, "late", 1, ms(t0, 200)), Turn::Admit);
        // Then the next in line.
        assert_eq!(send(&mut a, "new", 1, ms(t0, 205)), Turn::Defer);
        assert_eq!(send(&mut a, "fast", 1, ms(t0, 210)), Turn::Admit);
        assert_eq!(send(&mut a, "new", 1, ms(t0, 215)), Turn::Admit);
        assert_eq!(a.waiting(), 0);
    }

    /// Rule 2: with two free slots the two earliest waiters both get in.
    #[test]
    fn each_free_slot_is_kept_for_one_waiter() {
        let mut a = Admission::new(Duration::from_secs(1), 8);
        let t0 = Instant::now();
        for (k, w) in ["w1", "w2", "w3"].iter().enumerate() {
            assert_eq!(send(&mut a, w, 0, ms(t0, k as u64)), Turn::Defer);
        }
        assert_eq!(send(&mut a, "w3", 2, ms(t0, 50)), Turn::Defer);
        assert_eq!(send(&mut a, "w2", 2, ms(t0, 51)), Turn::Admit);
        // One slot left (the caller's count), still w1's.
        assert_eq!(send(&mut a, "w3", 1, ms(t0, 52)), Turn::Defer);
        assert_eq!(send(&mut a, "w1", 1, ms(t0, 53)), Turn::Admit);
        assert_eq!(send(&mut a, "w3", 1, ms(t0, 54)), Turn::Admit);
    }

    /// Rule 3, and the hub's fast worker against a late one: admitted
    /// batches alternate instead of one worker taking every slot.
    #[test]
    fn an_admitted_worker_queues_anew_and_two_workers_alternate() {
        let mut a = Admission::new(Duration::from_secs(1), 8);
        let t0 = Instant::now();
        let mut admitted = Vec::new();
        // Each round one slot frees and both send: "fast" first (its next
        // batch straight after its last was taken), "late" 50 ms later.
        // First come, first served, "fast" would take every slot.
        assert_eq!(send(&mut a, "late", 0, ms(t0, 0)), Turn::Defer);
        for round in 0..6u64 {
            let t = 100 * (round + 1);
            let mut free = 1;
            for (w, dt) in [("fast", 0), ("late", 50)] {
                if send(&mut a, w, free, ms(t0, t + dt)) == Turn::Admit {
                    admitted.push(w);
                    free -= 1;
                }
            }
        }
        assert_eq!(
            admitted,
            ["late", "fast", "late", "fast", "late", "fast"],
            "{admitted:?}"
        );
    }

    /// Rule 3: two sends admitted for one slot; the one that finds it taken
    /// keeps its place ahead of the workers that came later.
    #[test]
    fn a_send_that_loses_the_race_for_a_slot_keeps_its_place() {
        let mut a = Admission::new(Duration::from_secs(1), 8);
        let t0 = Instant::now();
        assert_eq!(send(&mut a, "w1", 0, ms(t0, 0)), Turn::Defer);
        assert_eq!(send(&mut a, "w2", 0, ms(t0, 10)), Turn::Defer);
        // Two slots free: both are admitted, then only w2's batch is queued.
        assert_eq!(a.offer("w1", 2, ms(t0, 100)), Turn::Admit);
        assert_eq!(a.offer("w2", 2, ms(t0, 101)), Turn::Admit);
        a.taken("w2");
        assert_eq!(a.offer("w1", 0, ms(t0, 102)), Turn::Defer);
        assert_eq!(send(&mut a, "w3", 0, ms(t0, 103)), Turn::Defer);
        // The next slot is still w1's.
        assert_eq!(send(&mut a, "w3", 1, ms(t0, 200)), Turn::Defer);
        assert_eq!(send(&mut a, "w1", 1, ms(t0, 201)), Turn::Admit);
    }

    /// Rule 4's clock restarts at an admission: a send admitted late in its
    /// wait that finds the slot taken has not gone silent.
    #[test]
    fn an_admitted_send_is_heard_from() {
        let mut a = Admission::new(Duration::from_millis(500), 8);
        let t0 = Instant::now();
        assert_eq!(send(&mut a, "w1", 0, ms(t0, 0)), Turn::Defer);
        assert_eq!(a.offer("w1", 1, ms(t0, 400)), Turn::Admit);
        assert_eq!(send(&mut a, "w2", 0, ms(t0, 850)), Turn::Defer);
        // 850 ms after its first deferral, 450 after its admission: w1 is
        // still first.
        assert_eq!(send(&mut a, "w2", 1, ms(t0, 860)), Turn::Defer);
        assert_eq!(send(&mut a, "w1", 1, ms(t0, 870)), Turn::Admit);
    }

    /// Rule 4: a waiter that stops sending gives its place up after `stale`.
    #[test]
    fn a_silent_waiter_loses_its_place() {
        let mut a = Admission::new(Duration::from_millis(500), 8);
        let t0 = Instant::now();
        assert_eq!(send(&mut a, "dead", 0, ms(t0, 0)), Turn::Defer);
        assert_eq!(send(&mut a, "alive", 0, ms(t0, 10)), Turn::Defer);
        assert_eq!(send(&mut a, "alive", 1, ms(t0, 400)), Turn::Defer);
        assert_eq!(send(&mut a, "alive", 1, ms(t0, 501)), Turn::Admit);
        assert_eq!(a.waiting(), 0);
    }

    /// Rule 5: beyond `max_waiting` a worker is deferred without a place.
    #[test]
    fn the_line_is_bounded() {
        let mut a = Admission::new(Duration::from_secs(1), 2);
        let t0 = Instant::now();
        for w in ["w1", "w2", "w3", "w4"] {
            assert_eq!(send(&mut a, w, 0, t0), Turn::Defer);
        }
        assert_eq!(a.waiting(), 2);
        // w3 has no place: it stands behind the line.
        assert_eq!(send(&mut a, "w3", 2, ms(t0, 1)), Turn::Defer);
        assert_eq!(send(&mut a, "w1", 2, ms(t0, 2)), Turn::Admit);
    }

    /// Equal times are ordered by name, so the line is the same on every run.
    #[test]
    fn equal_times_are_ordered_by_name() {
        let mut a = Admission::new(Duration::from_secs(1), 8);
        let t0 = Instant::now();
        assert_eq!(send(&mut a, "wb", 0, t0), Turn::Defer);
        assert_eq!(send(&mut a, "wa", 0, t0), Turn::Defer);
        assert_eq!(send(&mut a, "wb", 1, ms(t0, 1)), Turn::Defer);
        assert_eq!(send(&mut a, "wa", 1, ms(t0, 1)), Turn::Admit);
    }
}
