//! What every message starts with (magic, version, kind) and the limits its
//! decoder enforces.

/// Protocol version carried by every message.
pub const VERSION: u16 = 2;
pub const MAGIC: [u8; 4] = *b"TTHR";
/// Largest observation a message may carry (floats).
pub const MAX_OBS: usize = 65_536;
/// Largest number of transitions in one batch.
pub const MAX_BATCH: usize = 4096;
/// Largest string (bytes) and model blob (bytes).
pub const MAX_STRING: usize = 4096;
pub const MAX_BLOB: usize = 64 << 20;
/// Largest message any decoder accepts, and every process's zenoh receive
/// limit (zenoh's default is 1 GiB). Room for the largest legitimate ones: an
/// actor of up to [`MAX_BLOB`] and a batch of [`MAX_BATCH`] transitions at the
/// paper's observation (2 × 2885 floats each: 94.5 MB).
pub const MAX_MESSAGE: usize = 128 << 20;

/// Message kinds (the header's `kind` byte).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Kind {
    ActRequest = 1,
    ActReply = 2,
    TransitionBatch = 3,
    ActorVersion = 4,
    EpisodeRecord = 5,
    ErrorReply = 6,
    TrainAck = 7,
    Scan = 8,
    Odometry = 9,
    Waypoint = 10,
    Twist = 11,
}

impl Kind {
    pub(crate) fn from_u8(b: u8) -> Option<Kind> {
        Some(match b {
            1 => Kind::ActRequest,
            2 => Kind::ActReply,
            3 => Kind::TransitionBatch,
            4 => Kind::ActorVersion,
            5 => Kind::EpisodeRecord,
            6 => Kind::ErrorReply,
            7 => Kind::TrainAck,
            8 => Kind::Scan,
            9 => Kind::Odometry,
            10 => Kind::Waypoint,
            11 => Kind::Twist,
            _ => return None,
        })
    }
}
