//! Zenoh shared memory between the processes of one machine: whether a session uses it, and
//! the size of its pool.
//!
//! DESIGN.md §3: "co-located processes can use Zenoh shared memory". zenoh, built with its
//! `shared-memory` feature, copies every put, query and reply of 3 KiB or more that goes to a
//! session on the same machine into a shared-memory pool of the sender's, and sends only a
//! reference over the link; a session on another machine gets the bytes over the network as
//! before (the two sides find out which when their sessions open, by whether each can map the
//! other's segment). In this mesh that is every batch the router sends to a worker on its
//! machine, every reply, and every request of a robot (or simulated fleet) on it: one
//! Foundry-VLA-1.7B request carries 4.8 MB of images. With the 1.7B's frames the router moves
//! about four times as many requests per second (`bench-mesh --compare shared-memory`).
//!
//! zenoh locks every pool it maps into RAM (`mlock`): its own, and the pool of each peer whose
//! message it receives. That decides the rules here:
//! - **A process that may not lock memory without limit uses no shared memory.** A receiver
//!   that cannot lock a sender's pool drops that sender's messages, logging them only at debug
//!   level, and no process knows in advance how many peers' pools it will map. So shared memory
//!   is on only with `CAP_IPC_LOCK` or an unlimited `RLIMIT_MEMLOCK` (`ulimit -l unlimited`,
//!   `LimitMEMLOCK=infinity` in a systemd unit, `--cap-add IPC_LOCK` for Docker), and is off
//!   otherwise, which the start-up log says.
//! - **The pool is resident for the process's life**, so it is small: an eighth of what
//!   `/dev/shm` has free when the session opens, at most [`MAX_POOL_BYTES`] (one vision batch of
//!   8 1.7B requests is 38 MB; zenoh's default of 16 MiB holds 3 requests), and none below
//!   [`MIN_POOL_BYTES`]. A message that finds no room in the pool goes over the network.
//!   Locking a pool faults in all its pages, about 2 ms per MiB here, once per pool and process:
//!   the first requests after a mesh starts wait for it.
//!
//! A zenoh config file (`--zenoh-config`) that turns shared memory off, or sets a pool size of
//! its own, is obeyed; the lock rule above holds either way.

use std::fmt;
use std::path::Path;

use anyhow::{anyhow, Result};

/// The largest pool a session takes: more measured no faster with the 1.7B's frames.
pub const MAX_POOL_BYTES: u64 = 64 << 20;
/// The smallest pool worth having: one 1.7B request with room to spare.
pub const MIN_POOL_BYTES: u64 = 8 << 20;
/// The share of `/dev/shm`'s free space one session takes, so that the processes of a machine
/// (a router, a worker per stage, a zenohd, a fleet) leave most of it to others.
const SHARE_OF_FREE: u64 = 8;
/// Where zenoh's segments live on Linux.
pub const SHM_DIR: &str = "/dev/shm";
/// `CAP_IPC_LOCK`'s bit in a capability set (linux/capability.h).
const CAP_IPC_LOCK: u32 = 14;

const ENABLED: &str = "transport/shared_memory/enabled";
const POOL_SIZE: &str = "transport/shared_memory/transport_optimization/pool_size";

/// What a session's shared memory was set to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SharedMemory {
    /// Large messages to sessions on this machine go through a pool of `bytes`.
    Pool {
        /// The pool's size.
        bytes: u64,
        /// Why this size.
        from: PoolSource,
    },
    /// Every message goes over the network, for this reason.
    Off(String),
}

/// Where a pool's size came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoolSource {
    /// An eighth of this many free bytes of `/dev/shm` (capped).
    FreeSpace(u64),
    /// The zenoh config file.
    ConfigFile,
}

/// How much memory this process may lock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LockLimit {
    /// Any amount: `CAP_IPC_LOCK`, or an unlimited `RLIMIT_MEMLOCK`.
    Unlimited,
    /// At most this many bytes (`RLIMIT_MEMLOCK`).
    Bytes(u64),
}

impl fmt::Display for SharedMemory {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let size = |bytes: u64| format!("a pool of {}", mib(bytes));
        match self {
            SharedMemory::Pool {
                bytes,
                from: PoolSource::FreeSpace(free),
            } => write!(
                f,
                "{} for messages to processes on this machine ({} of {SHM_DIR} free)",
                size(*bytes),
                mib(*free)
            ),
            SharedMemory::Pool {
                bytes,
                from: PoolSource::ConfigFile,
            } => write!(
                f,
                "{} (from the zenoh config file) for messages to processes on this machine",
                size(*bytes)
            ),
            SharedMemory::Off(why) => write!(f, "off: {why}"),
        }
    }
}

fn mib(bytes: u64) -> String {
    format!("{} MiB", bytes >> 20)
}

/// The pool a session takes when `free` bytes of `/dev/shm` are free; `None`: too little.
pub fn pool_for(free: u64) -> Option<u64> {
    let pool = (free / SHARE_OF_FREE).min(MAX_POOL_BYTES);
    (pool >= MIN_POOL_BYTES).then_some(pool)
}

/// The free bytes of the filesystem at `dir`; `None` when there is none.
pub fn free_bytes(dir: &Path) -> Option<u64> {
    let stat = nix::sys::statvfs::statvfs(dir).ok()?;
    Some(stat.blocks_available().saturating_mul(stat.fragment_size()))
}

/// How much memory this process may lock.
pub fn lock_limit() -> LockLimit {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    if has_capability(&status, CAP_IPC_LOCK) {
        return LockLimit::Unlimited;
    }
    match nix::sys::resource::getrlimit(nix::sys::resource::Resource::RLIMIT_MEMLOCK) {
        Ok((soft, _)) if soft == nix::sys::resource::RLIM_INFINITY => LockLimit::Unlimited,
        Ok((soft, _)) => LockLimit::Bytes(soft),
        Err(_) => LockLimit::Bytes(0),
    }
}

/// Whether the effective set (`CapEff:` of a `/proc/PID/status` text) holds capability `bit`.
fn has_capability(status: &str, bit: u32) -> bool {
    status
        .lines()
        .find_map(|line| line.strip_prefix("CapEff:"))
        .and_then(|hex| u64::from_str_radix(hex.trim(), 16).ok())
        .is_some_and(|set| set >> bit & 1 == 1)
}

/// [`configure`] for this process on this machine, logged: at info for the process's first
/// session, at debug for the others (`up` opens five).
pub fn apply(config: &mut zenoh::Config) -> Result<SharedMemory> {
    static FIRST: std::sync::Once = std::sync::Once::new();
    let state = configure(config, free_bytes(Path::new(SHM_DIR)), lock_limit())?;
    let mut first = false;
    FIRST.call_once(|| first = true);
    if first {
        tracing::info!("zenoh shared memory: {state}");
    } else {
        tracing::debug!("zenoh shared memory: {state}");
    }
    Ok(state)
}

/// Sizes zenoh's shared-memory pool in `config`, or turns shared memory off, given the free
/// bytes of `/dev/shm` (`None`: there is no `/dev/shm`) and how much the process may lock.
pub fn configure(
    config: &mut zenoh::Config,
    free: Option<u64>,
    lock: LockLimit,
) -> Result<SharedMemory> {
    if config.get_json(ENABLED).ok().as_deref() == Some("false") {
        return Ok(SharedMemory::Off(
            "the zenoh config file turns it off".to_owned(),
        ));
    }
    if let LockLimit::Bytes(limit) = lock {
        turn_off(config)?;
        return Ok(SharedMemory::Off(format!(
            "zenoh locks every pool it maps into RAM, and this process may lock only {} \
             (RLIMIT_MEMLOCK, no CAP_IPC_LOCK); a peer's pool it could not lock would lose \
             that peer's messages",
            if limit < 1 << 20 {
                format!("{limit} bytes")
            } else {
                mib(limit)
            }
        )));
    }
    let pool = config.get_json(POOL_SIZE).ok();
    if pool != zenoh::Config::default().get_json(POOL_SIZE).ok() {
        let bytes = pool.and_then(|p| p.parse().ok()).unwrap_or(0);
        return Ok(SharedMemory::Pool {
            bytes,
            from: PoolSource::ConfigFile,
        });
    }
    let Some(free) = free else {
        turn_off(config)?;
        return Ok(SharedMemory::Off(format!("this machine has no {SHM_DIR}")));
    };
    match pool_for(free) {
        Some(bytes) => {
            set(config, POOL_SIZE, bytes.to_string())?;
            Ok(SharedMemory::Pool {
                bytes,
                from: PoolSource::FreeSpace(free),
            })
        }
        None => {
            turn_off(config)?;
            Ok(SharedMemory::Off(format!(
                "{SHM_DIR} has {} free, and a pool needs {SHARE_OF_FREE} × {}",
                mib(free),
                mib(MIN_POOL_BYTES)
            )))
        }
    }
}

/// Turns shared memory off in `config`: every message of the session goes over the network.
pub fn turn_off(config: &mut zenoh::Config) -> Result<()> {
    set(config, ENABLED, "false".to_owned())
}

fn set(config: &mut zenoh::Config, key: &str, value: String) -> Result<()> {
    config
        .insert_json5(key, &value)
        .map_err(|e| anyhow!("zenoh config {key} = {value}: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    const ROOMY: Option<u64> = Some(24 << 30);

    fn pool_size(config: &zenoh::Config) -> u64 {
        config.get_json(POOL_SIZE).unwrap().parse().unwrap()
    }

    fn enabled(config: &zenoh::Config) -> bool {
        config.get_json(ENABLED).unwrap() == "true"
    }

    #[test]
    fn a_session_takes_an_eighth_of_the_free_space_within_bounds() {
        assert_eq!(pool_for(24 << 30), Some(MAX_POOL_BYTES));
        assert_eq!(pool_for(256 << 20), Some(32 << 20));
        assert_eq!(pool_for(64 << 20), Some(MIN_POOL_BYTES));
        assert_eq!(pool_for((64 << 20) - 1), None);
        assert_eq!(pool_for(0), None);
    }

    #[test]
    fn the_pool_follows_the_free_space_and_is_off_without_enough() {
        let mut roomy = zenoh::Config::default();
        let got = configure(&mut roomy, Some(400 << 20), LockLimit::Unlimited).unwrap();
        assert_eq!(
            got,
            SharedMemory::Pool {
                bytes: 50 << 20,
                from: PoolSource::FreeSpace(400 << 20)
            }
        );
        assert_eq!(pool_size(&roomy), 50 << 20);
        assert!(enabled(&roomy));

        // Docker's default /dev/shm once other processes took some of it.
        let mut cramped = zenoh::Config::default();
        let got = configure(&mut cramped, Some(40 << 20), LockLimit::Unlimited).unwrap();
        assert!(
            matches!(&got, SharedMemory::Off(why) if why.contains("40 MiB free")),
            "{got}"
        );
        assert!(!enabled(&cramped));

        let mut none = zenoh::Config::default();
        let got = configure(&mut none, None, LockLimit::Unlimited).unwrap();
        assert!(matches!(got, SharedMemory::Off(_)), "{got}");
        assert!(!enabled(&none));
    }

    #[test]
    fn a_process_that_may_lock_only_a_little_memory_uses_none() {
        for limit in [8 << 20, 64 << 10, 0, 1 << 40] {
            let mut config = zenoh::Config::default();
            let got = configure(&mut config, ROOMY, LockLimit::Bytes(limit)).unwrap();
            assert!(
                matches!(&got, SharedMemory::Off(why) if why.contains("RLIMIT_MEMLOCK")),
                "{got}"
            );
            assert!(!enabled(&config), "limit {limit}");
        }
    }

    #[test]
    fn a_config_file_that_turns_it_off_or_sizes_the_pool_is_obeyed() {
        let mut off = zenoh::Config::default();
        turn_off(&mut off).unwrap();
        let got = configure(&mut off, ROOMY, LockLimit::Unlimited).unwrap();
        assert!(matches!(got, SharedMemory::Off(_)), "{got}");
        assert!(!enabled(&off));

        let mut sized = zenoh::Config::default();
        set(&mut sized, POOL_SIZE, (32u64 << 20).to_string()).unwrap();
        let got = configure(&mut sized, ROOMY, LockLimit::Unlimited).unwrap();
        assert_eq!(
            got,
            SharedMemory::Pool {
                bytes: 32 << 20,
                from: PoolSource::ConfigFile
            }
        );
        assert_eq!(pool_size(&sized), 32 << 20);
    }

    #[test]
    fn the_effective_capability_set_is_read_from_the_status_text() {
        let status =
            |eff: &str| format!("Name:\tvla-mesh\nCapPrm:\t000001ffffffffff\nCapEff:\t{eff}\n");
        assert!(has_capability(&status("0000000000004000"), CAP_IPC_LOCK));
        assert!(has_capability(&status("000001fffeffffff"), CAP_IPC_LOCK));
        assert!(!has_capability(&status("000001fffeffbfff"), CAP_IPC_LOCK));
        assert!(!has_capability(&status("0000000000000000"), CAP_IPC_LOCK));
        assert!(!has_capability("Name:\tno caps line\n", CAP_IPC_LOCK));
    }

    #[test]
    fn the_free_space_of_a_real_filesystem_is_read() {
        let free = free_bytes(&std::env::temp_dir()).expect("the temp folder has a filesystem");
        assert!(free > 0);
        assert_eq!(free_bytes(Path::new("/no/such/folder/anywhere")), None);
    }
}
