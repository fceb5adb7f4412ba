//! Chunks decompressed ahead of the reader: while [`super::read::DataReader`] reads the records
//! of one chunk, the next compressed chunks of the file are decompressed and their CRCs checked
//! on threads of their own, so that an MCAP's decoding uses both cores.
//!
//! Nothing changes in what a reader sees: a chunk decompressed ahead gives the records, or the
//! error, that decompressing it in place gives (the same function runs), when the reader gets
//! to it. Looking for the next chunks reads record headers only; a header that does not parse
//! stops the looking, and the reader reports it when it gets there.

use std::borrow::Cow;
use std::collections::VecDeque;
use std::sync::mpsc;

use super::read::{ReadError, chunk_records, record_at};

/// Chunks handed to the threads at most, the one being waited for included.
const DEPTH: usize = 4;
/// Threads decompressing (the pose pass of an ingest only decompresses: it keeps both busy).
const THREADS: usize = 2;

/// A chunk's records, decompressed and checked, or why not.
type Records = Result<Vec<u8>, ReadError>;

/// A chunk record to decompress: its file offset, a copy of its body, and where its records go.
struct Job {
    at: usize,
    body: Vec<u8>,
    done: mpsc::Sender<Records>,
}

/// The chunks being decompressed ahead of a reader (see the module docs).
#[derive(Default)]
pub(crate) struct Ahead {
    /// The threads' jobs, once a chunk was handed over.
    jobs: Option<mpsc::Sender<Job>>,
    /// The chunks handed over and not yet taken, in file order: their file offsets and records.
    queued: VecDeque<(usize, mpsc::Receiver<Records>)>,
    /// Where the looking for the next chunk goes on; `None` at the end of the data section or
    /// at a record that does not parse.
    next: Option<usize>,
    /// Whether the looking started.
    started: bool,
}

impl Ahead {
    /// Hands the compressed chunks of `file` from byte `from` on to the threads until [`DEPTH`]
    /// are queued.
    pub(crate) fn fill(&mut self, file: &[u8], from: usize) {
        if !self.started {
            self.started = true;
            self.next = Some(from);
        }
        while self.queued.len() < DEPTH {
            let Some(pos) = self.next.filter(|&p| p < file.len()) else {
                self.next = None;
                return;
            };
            let Ok((opcode, start, end)) = record_at(file, pos, String::new) else {
                self.next = None;
                return;
            };
            self.next = Some(end);
            match opcode {
                super::read::op::CHUNK => {}
                super::read::op::DATA_END | super::read::op::FOOTER => {
                    self.next = None;
                    return;
                }
                _ => continue,
            }
            let body = &file[start..end];
            if !is_compressed(body) {
                continue;
            }
            if self.jobs.is_none() {
                self.jobs = spawn();
            }
            let (done, records) = mpsc::channel();
            let job = Job {
                at: pos,
                body: body.to_vec(),
                done,
            };
            if self
                .jobs
                .as_ref()
                .is_none_or(|jobs| jobs.send(job).is_err())
            {
                self.next = None;
                return;
            }
            self.queued.push_back((pos, records));
        }
    }

    /// The records of the chunk at file offset `at` if it was handed over (waiting for them),
    /// else `None`: the reader decompresses it itself.
    pub(crate) fn take(&mut self, at: usize) -> Option<Result<Cow<'static, [u8]>, ReadError>> {
        while self.queued.front().is_some_and(|q| q.0 < at) {
            self.queued.pop_front();
        }
        if self.queued.front().is_none_or(|q| q.0 != at) {
            return None;
        }
        let (_, records) = self.queued.pop_front()?;
        // A thread that is gone gives nothing: the reader decompresses the chunk itself.
        records.recv().ok().map(|r| r.map(Cow::Owned))
    }
}

/// The decompressing threads, sharing one queue of jobs; they end when their reader drops the
/// job sender. `None` when no thread can be started (the reader then decompresses in place).
fn spawn() -> Option<mpsc::Sender<Job>> {
    let (jobs, job_rx) = mpsc::channel::<Job>();
    let job_rx = std::sync::Arc::new(std::sync::Mutex::new(job_rx));
    let mut started = 0;
    for _ in 0..THREADS {
        let job_rx = job_rx.clone();
        let worker = move || {
            loop {
                let job = match job_rx.lock() {
                    Ok(rx) => rx.recv(),
                    Err(_) => return,
                };
                let Ok(job) = job else { return };
                let records = chunk_records(&job.body, job.at).map(Cow::into_owned);
                // A reader that stopped waiting no longer wants the records.
                let _ = job.done.send(records);
            }
        };
        let name = "lts-mcap-chunks".to_owned();
        if std::thread::Builder::new().name(name).spawn(worker).is_ok() {
            started += 1;
        }
    }
    (started > 0).then_some(jobs)
}

/// Whether the chunk record `body` names a compression (its header parses and the name is not
/// empty). An uncompressed chunk's records are read in place.
fn is_compressed(body: &[u8]) -> bool {
    // Start and end time, uncompressed size, CRC, then the compression's length and name.
    const LEN_AT: usize = 8 + 8 + 8 + 4;
    body.get(LEN_AT..LEN_AT + 4)
        .and_then(|b| b.try_into().ok())
        .is_some_and(|b: [u8; 4]| u32::from_le_bytes(b) > 0)
}
