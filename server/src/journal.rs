//! The transition journal of a hub's run: every transition batch is appended
//! (and flushed to the disk) before it is acknowledged, so a server killed at
//! any moment loses no acknowledged transition. On `--resume` the records past
//! the checkpoint's last one are replayed into the learner; a checkpoint makes
//! the records it holds redundant, and the segments holding only those are
//! deleted.
//!
//! - Layout: `journal/{first record:020}.seg`, each a run of records
//!   `u64 record | u32 length | u32 crc32 | payload` (little-endian; the payload
//!   is the `TransitionBatch` message as it was received). Records are numbered
//!   from 1 and never reused; each start and each checkpoint opens a new segment.
//! - A record cut short at the end of the newest segment (a kill mid-write:
//!   never acknowledged) is cut off when the journal opens; a damaged record
//!   anywhere else is an error, not silently skipped.
//! - A batch sent again because its acknowledgement was lost with the server
//!   is recognised by its SHA-256 among the last [`RECENT`] records and
//!   acknowledged without being stored twice; those digests survive the
//!   deletion of their segments in `journal/recent.json`.
//!
//! Hand-written: a write-ahead log of opaque records with checksums and
//! segment deletion is a page of code; the embedded-database crates would
//! bring their own formats and threads for it.

use artifacts::write_json_atomic;
use sha2::{Digest, Sha256};
use std::collections::{HashSet, VecDeque};
use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// Digests of the newest records kept for recognising a batch sent again.
pub const RECENT: usize = 4096;
/// A record's header: record number, payload length, payload crc32.
const HEADER: usize = 16;
const RECENT_FILE: &str = "recent.json";

#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    #[error("transition journal {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("transition journal {path}: record at byte {offset} is damaged ({why})")]
    Damaged {
        path: PathBuf,
        offset: u64,
        why: String,
    },
    #[error("transition journal {0}: {1}")]
    Recent(PathBuf, String),
    #[error("transition journal record {record} is not a valid batch for this run: {why}")]
    Invalid { record: u64, why: String },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> JournalError + '_ {
    move |source| JournalError::Io {
        path: path.to_path_buf(),
        source,
    }
}

pub type BatchDigest = [u8; 32];

/// What is called with each record read: its number and payload.
pub type Visit<'a> = dyn FnMut(u64, &[u8]) -> Result<(), JournalError> + 'a;

pub fn digest(payload: &[u8]) -> BatchDigest {
    Sha256::digest(payload).into()
}

#[derive(serde::Serialize, serde::Deserialize, Default)]
struct Recent {
    /// Hex SHA-256 of the newest records, oldest first.
    digests: Vec<String>,
}

pub struct Journal {
    dir: PathBuf,
    /// The segment appended to, and the first record number it holds.
    segment: File,
    segment_path: PathBuf,
    next: u64,
    /// Flush each record to the disk (`fdatasync`) before it is acknowledged:
    /// without it a record survives a killed process but not a power cut.
    sync: bool,
    recent: VecDeque<BatchDigest>,
    recent_set: HashSet<BatchDigest>,
}

/// The segments of `dir`, oldest first, with their first record numbers.
fn segments(dir: &Path) -> Result<Vec<(u64, PathBuf)>, JournalError> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(dir).map_err(io(dir))? {
        let p = e.map_err(io(dir))?.path();
        let first = p
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_suffix(".seg"))
            .and_then(|n| n.parse::<u64>().ok());
        if let Some(first) = first {
            v.push((first, p));
        }
    }
    v.sort();
    Ok(v)
}

/// Reads `path`'s records in order; `tail_may_tear`: a record cut short or
/// damaged at the very end is cut off the file (the newest segment at open),
/// otherwise an error. Returns the last record number read.
fn scan(path: &Path, tail_may_tear: bool, f: &mut Visit<'_>) -> Result<Option<u64>, JournalError> {
    let mut bytes = Vec::new();
    File::open(path)
        .and_then(|mut file| file.read_to_end(&mut bytes))
        .map_err(io(path))?;
    let mut at = 0usize;
    let mut last = None;
    while at < bytes.len() {
        let rest = &bytes[at..];
        let n = rest
            .get(8..12)
            .map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")) as usize);
        let whole = n.filter(|n| rest.len() >= HEADER + n);
        let damage = match whole {
            None => Some("cut short"),
            Some(n) => {
                let crc = u32::from_le_bytes(rest[12..16].try_into().expect("4 bytes"));
                (crc32fast::hash(&rest[HEADER..HEADER + n]) != crc).then_some("checksum mismatch")
            }
        };
        let reaches_end = whole.is_none_or(|n| at + HEADER + n == bytes.len());
        if let Some(why) = damage {
            if !(tail_may_tear && reaches_end) {
                return Err(JournalError::Damaged {
                    path: path.to_path_buf(),
                    offset: at as u64,
                    why: why.into(),
                });
            }
            // Written while the server was killed: never acknowledged.
            tracing::warn!(
                "{}: cutting off the last record ({why}) at byte {at}: the server was killed writing it",
                path.display()
            );
            let file = OpenOptions::new()
                .write(true)
                .open(path)
                .map_err(io(path))?;
            file.set_len(at as u64).map_err(io(path))?;
            file.sync_all().map_err(io(path))?;
            break;
        }
        let n = whole.expect("checked");
        let record = u64::from_le_bytes(rest[0..8].try_into().expect("8 bytes"));
        f(record, &rest[HEADER..HEADER + n])?;
        last = Some(record);
        at += HEADER + n;
    }
    Ok(last)
}

fn create_segment(dir: &Path, first: u64) -> Result<(File, PathBuf), JournalError> {
    let path = dir.join(format!("{first:020}.seg"));
    let f = OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .map_err(io(&path))?;
    // The new file's name must survive a power cut too.
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io(dir))?;
    Ok((f, path))
}

impl Journal {
    /// Opens the journal in `dir`: a new one (anything there is removed)
    /// unless `resume`, when the records there are checked, their digests
    /// remembered, those after `after` handed to `replay` oldest first (in
    /// the same pass), and appending goes on after the newest. Returns the
    /// journal and how many records were replayed.
    pub fn open(
        dir: &Path,
        resume: bool,
        sync: bool,
        after: u64,
        replay: &mut Visit<'_>,
    ) -> Result<(Journal, u64), JournalError> {
        if !resume && dir.exists() {
            std::fs::remove_dir_all(dir).map_err(io(dir))?;
        }
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let mut recent = VecDeque::new();
        let recent_path = dir.join(RECENT_FILE);
        if resume && recent_path.exists() {
            let text = std::fs::read_to_string(&recent_path).map_err(io(&recent_path))?;
            let r: Recent = serde_json::from_str(&text)
                .map_err(|e| JournalError::Recent(recent_path.clone(), e.to_string()))?;
            for h in r.digests {
                let mut d = [0u8; 32];
                hex::decode_to_slice(&h, &mut d)
                    .map_err(|e| JournalError::Recent(recent_path.clone(), e.to_string()))?;
                recent.push_back(d);
            }
        }
        let segs = segments(dir)?;
        let (mut next, mut replayed) = (1u64, 0u64);
        for (i, (first, path)) in segs.iter().enumerate() {
            next = next.max(*first);
            let newest = i + 1 == segs.len();
            let last = scan(path, newest, &mut |record, payload| {
                recent.push_back(digest(payload));
                if record > after {
                    replayed += 1;
                    replay(record, payload)?;
                }
                Ok(())
            })?;
            if let Some(l) = last {
                next = next.max(l + 1);
            }
        }
        while recent.len() > RECENT {
            recent.pop_front();
        }
        let (segment, segment_path) = create_segment(dir, next)?;
        let recent_set = recent.iter().copied().collect();
        let journal = Journal {
            dir: dir.to_path_buf(),
            segment,
            segment_path,
            next,
            sync,
            recent,
            recent_set,
        };
        Ok((journal, replayed))
    }

    /// Whether a record with this digest is among the newest [`RECENT`].
    pub fn holds(&self, d: &BatchDigest) -> bool {
        self.recent_set.contains(d)
    }

    /// Appends a record (flushed to the disk when the journal syncs); its number.
    pub fn append(&mut self, payload: &[u8], d: BatchDigest) -> Result<u64, JournalError> {
        let record = self.next;
        let mut header = [0u8; HEADER];
        header[..8].copy_from_slice(&record.to_le_bytes());
        header[8..12].copy_from_slice(&(payload.len() as u32).to_le_bytes());
        header[12..].copy_from_slice(&crc32fast::hash(payload).to_le_bytes());
        let path = &self.segment_path;
        // Header and payload as they are (a kill between the two writes
        // leaves a torn record, which the next open cuts off).
        self.segment.write_all(&header).map_err(io(path))?;
        self.segment.write_all(payload).map_err(io(path))?;
        if self.sync {
            self.segment.sync_data().map_err(io(path))?;
        }
        self.next += 1;
        self.recent.push_back(d);
        self.recent_set.insert(d);
        while self.recent.len() > RECENT {
            if let Some(old) = self.recent.pop_front() {
                self.recent_set.remove(&old);
            }
        }
        Ok(record)
    }

    /// A checkpoint holds every record up to `through`: start a new segment,
    /// save the recent digests, delete the segments holding nothing newer.
    pub fn checkpointed(&mut self, through: u64) -> Result<(), JournalError> {
        let (segment, path) = create_segment(&self.dir, self.next)?;
        self.segment = segment;
        self.segment_path = path;
        let recent = Recent {
            digests: self.recent.iter().map(hex::encode).collect(),
        };
        let rp = self.dir.join(RECENT_FILE);
        write_json_atomic(&rp, &recent).map_err(|e| JournalError::Recent(rp, e.to_string()))?;
        let segs = segments(&self.dir)?;
        for w in segs.windows(2) {
            let ((_, path), (next_first, _)) = (&w[0], &w[1]);
            if next_first.saturating_sub(1) <= through {
                std::fs::remove_file(path).map_err(io(path))?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("tether-journal-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    /// Opens `d` (resuming), with the records after `after` it replays.
    fn reopen(d: &Path, after: u64) -> (Journal, Vec<(u64, Vec<u8>)>) {
        let mut v = Vec::new();
        let (j, n) = Journal::open(d, true, false, after, &mut |r, p| {
            v.push((r, p.to_vec()));
            Ok(())
        })
        .unwrap();
        assert_eq!(n as usize, v.len());
        (j, v)
    }

    /// A new journal in `d`.
    fn fresh(d: &Path, sync: bool) -> Journal {
        Journal::open(d, false, sync, 0, &mut |_, _| Ok(()))
            .unwrap()
            .0
    }

    #[test]
    fn records_past_the_checkpoint_come_back_after_a_restart() {
        let d = tmp("restart");
        let mut j = fresh(&d, true);
        for i in 0..5u8 {
            assert_eq!(j.append(&[i; 10], digest(&[i; 10])).unwrap(), i as u64 + 1);
        }
        j.checkpointed(3).unwrap();
        j.append(b"six", digest(b"six")).unwrap();
        drop(j);
        let (j, got) = reopen(&d, 3);
        assert_eq!(
            got,
            vec![(4, vec![3; 10]), (5, vec![4; 10]), (6, b"six".to_vec())]
        );
        // Numbering goes on; a batch sent again is known by its digest.
        assert!(j.holds(&digest(&[0; 10])));
        assert!(j.holds(&digest(b"six")));
        assert!(!j.holds(&digest(b"seven")));
        let mut j = j;
        assert_eq!(j.append(b"seven", digest(b"seven")).unwrap(), 7);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_checkpoint_deletes_the_segments_it_holds() {
        let d = tmp("delete");
        let mut j = fresh(&d, false);
        j.append(b"a", digest(b"a")).unwrap();
        j.append(b"b", digest(b"b")).unwrap();
        j.checkpointed(1).unwrap(); // record 2 is not held: its segment stays
        assert_eq!(segments(&d).unwrap().len(), 2);
        j.append(b"c", digest(b"c")).unwrap();
        j.checkpointed(3).unwrap();
        assert_eq!(segments(&d).unwrap().len(), 1);
        // Nothing left to replay, and the digests outlive their segments.
        drop(j);
        let (j, replayed) = reopen(&d, 0);
        assert!(replayed.is_empty());
        assert!(j.holds(&digest(b"a")) && j.holds(&digest(b"c")));
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_record_torn_by_a_kill_is_cut_off_and_damage_elsewhere_is_an_error() {
        let d = tmp("torn");
        let mut j = fresh(&d, false);
        j.append(b"whole", digest(b"whole")).unwrap();
        j.append(b"torn record", digest(b"torn record")).unwrap();
        let seg = j.segment_path.clone();
        drop(j);
        let len = std::fs::metadata(&seg).unwrap().len();
        OpenOptions::new()
            .write(true)
            .open(&seg)
            .unwrap()
            .set_len(len - 3)
            .unwrap();
        let (mut j, got) = reopen(&d, 0);
        assert_eq!(got, vec![(1, b"whole".to_vec())]);
        // The torn record's number is reused only if it never got written.
        assert_eq!(j.append(b"next", digest(b"next")).unwrap(), 2);
        drop(j);
        // A flipped byte in an older segment's record: refused, with where.
        let mut bytes = std::fs::read(&seg).unwrap();
        bytes[HEADER + 1] ^= 0xff;
        std::fs::write(&seg, bytes).unwrap();
        let e = Journal::open(&d, true, false, 0, &mut |_, _| Ok(()))
            .err()
            .expect("refused");
        assert!(e.to_string().contains("checksum mismatch"), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_new_run_starts_an_empty_journal() {
        let d = tmp("fresh");
        let mut j = fresh(&d, false);
        j.append(b"old run", digest(b"old run")).unwrap();
        drop(j);
        let j = fresh(&d, false);
        assert!(!j.holds(&digest(b"old run")));
        drop(j);
        assert!(reopen(&d, 0).1.is_empty());
        std::fs::remove_dir_all(&d).unwrap();
    }
}
