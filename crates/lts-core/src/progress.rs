//! Progress of long work: the one interface every stage reports through and every front end
//! draws (a terminal bar in `lts`, nothing in tests).
//!
//! Work is a sequence of phases ("hashing", "epoch 3/40", "scoring"), each with a count of units
//! done out of an optional total; between them a stage may say a line worth keeping (an epoch's
//! loss, a session that was skipped). Every method takes `&self` and the trait is `Sync`, so a
//! rayon loop can report from any thread.

/// What a phase counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unit {
    /// Things: scans, batches, submaps, tasks, sessions.
    Items,
    /// Bytes of input.
    Bytes,
}

/// A receiver of progress. Every method has a default that does nothing.
pub trait Progress: Sync {
    /// A phase begins: `name`, counting `unit`s up to `total` (None: unknown). The position
    /// starts at zero.
    fn phase(&self, _name: &str, _total: Option<u64>, _unit: Unit) {}
    /// The position within the phase (units done).
    fn position(&self, _done: u64) {}
    /// `n` more units done.
    fn inc(&self, _n: u64) {}
    /// A short note on the current state, shown beside the count (replaced by the next one).
    fn status(&self, _text: &str) {}
    /// A line worth keeping (printed above any bar).
    fn line(&self, _text: &str) {}
    /// The phase is over: the bar, if any, is cleared.
    fn finish(&self) {}
}

/// Progress that goes nowhere.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoProgress;

impl Progress for NoProgress {}

/// A duration for people: `45 s`, `12 min`, `2 h 05 min` (rounded; `?` when not finite).
pub fn duration_words(seconds: f64) -> String {
    if !seconds.is_finite() || seconds < 0.0 {
        return "?".to_owned();
    }
    let s = seconds.round() as u64;
    match s {
        0..=99 => format!("{s} s"),
        100..=5999 => format!("{} min", (s + 30) / 60),
        _ => {
            let m = (s + 30) / 60;
            format!("{} h {:02} min", m / 60, m % 60)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    #[derive(Default)]
    struct Recorder(Mutex<Vec<String>>);

    impl Progress for Recorder {
        fn phase(&self, name: &str, total: Option<u64>, _: Unit) {
            self.0
                .lock()
                .expect("lock")
                .push(format!("{name}/{total:?}"));
        }
        fn line(&self, text: &str) {
            self.0.lock().expect("lock").push(text.to_owned());
        }
    }

    #[test]
    fn durations_read_as_people_say_them() {
        assert_eq!(duration_words(44.6), "45 s");
        assert_eq!(duration_words(99.0), "99 s");
        assert_eq!(duration_words(100.0), "2 min");
        assert_eq!(duration_words(725.0), "12 min");
        assert_eq!(duration_words(7500.0), "2 h 05 min");
        assert_eq!(duration_words(f64::NAN), "?");
        assert_eq!(duration_words(-1.0), "?");
    }

    #[test]
    fn defaults_do_nothing_and_overrides_are_called() {
        let quiet: &dyn Progress = &NoProgress;
        quiet.phase("x", Some(3), Unit::Items);
        quiet.inc(1);
        let r = Recorder::default();
        let p: &dyn Progress = &r;
        p.phase("scoring", Some(4), Unit::Items);
        p.position(2);
        p.line("done");
        assert_eq!(
            *r.0.lock().expect("lock"),
            vec!["scoring/Some(4)".to_owned(), "done".to_owned()]
        );
    }
}
