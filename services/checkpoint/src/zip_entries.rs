//! The torch.save zip container: finding the checkpoint root and reading entries with size checks.
//!
//! In: an opened `.pt` file. Out: the root folder name and the bytes of `data.pkl`, `byteorder`
//! and `data/<key>` entries. The root is the folder that holds `data.pkl`; torch names it after
//! the file stem (`checkpoint_1/`, `action_head--10_checkpoint/`), not necessarily `archive/`
//! (golden/README.md, "Details of the `.pt` files"). Optional entries that newer torch writes
//! (`.format_version`, `.storage_alignment`, `.data/serialization_id`) are never required
//! (spec/vat.md §8).
//!
//! Every entry is size-checked before any buffer is allocated: its declared size must be within
//! a limit, the buffer is reserved fallibly, and reading must yield exactly the declared number
//! of bytes. The extra one-byte probe after the last byte both catches a deflate stream that
//! inflates past its header (a zip bomb) and makes the zip reader verify the CRC, which it only
//! does on reaching the end of an entry.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::Path;

use zip::ZipArchive;

use crate::CheckpointError;

/// A `.pt` archive opened for reading.
pub(crate) struct Archive {
    zip: ZipArchive<BufReader<File>>,
    /// `<root>/` including the trailing slash.
    root: String,
}

/// Chunk size for reading storages, so progress is reported while multi-GB storages load.
const CHUNK: usize = 8 << 20;

impl Archive {
    pub(crate) fn open(path: &Path) -> Result<Archive, CheckpointError> {
        let io_err = |op, source| CheckpointError::Io {
            op,
            path: path.to_path_buf(),
            source,
        };
        let mut file = File::open(path).map_err(|e| io_err("open", e))?;
        let mut magic = [0u8; 2];
        let n = file.read(&mut magic).map_err(|e| io_err("read", e))?;
        // The legacy format is a bare pickle stream, which starts with PROTO (0x80).
        if n == 2 && magic[0] == 0x80 && (2..=5).contains(&magic[1]) {
            return Err(CheckpointError::LegacyFormat {
                path: path.to_path_buf(),
            });
        }
        let file = File::open(path).map_err(|e| io_err("open", e))?;
        let zip =
            ZipArchive::new(BufReader::new(file)).map_err(|source| CheckpointError::NotAZip {
                path: path.to_path_buf(),
                source,
            })?;
        let root = find_root(zip.file_names())?;
        Ok(Archive { zip, root })
    }

    /// The zip entry name of `<root>/<rel>`.
    pub(crate) fn entry_name(&self, rel: &str) -> String {
        format!("{}{rel}", self.root)
    }

    /// The declared uncompressed size of `<root>/<rel>`, or `None` when it is absent.
    pub(crate) fn entry_size(&mut self, rel: &str) -> Result<Option<u64>, CheckpointError> {
        let name = self.entry_name(rel);
        let Some(index) = self.zip.index_for_name(&name) else {
            return Ok(None);
        };
        let entry = self
            .zip
            .by_index_raw(index)
            .map_err(|source| CheckpointError::Zip {
                entry: name.clone(),
                source,
            })?;
        Ok(Some(entry.size()))
    }

    /// Reads `<root>/<rel>` whole, or returns `None` when it is absent. `progress` gets the
    /// bytes read so far within this entry after every chunk.
    pub(crate) fn read(
        &mut self,
        rel: &str,
        limit: u64,
        progress: &mut dyn FnMut(u64),
    ) -> Result<Option<Vec<u8>>, CheckpointError> {
        let name = self.entry_name(rel);
        let Some(index) = self.zip.index_for_name(&name) else {
            return Ok(None);
        };
        let zip_err = |source| CheckpointError::Zip {
            entry: name.clone(),
            source,
        };
        let mut entry = self.zip.by_index(index).map_err(zip_err)?;
        let declared = entry.size();
        if declared > limit {
            return Err(CheckpointError::EntryTooLarge {
                entry: name,
                size: declared,
                limit,
            });
        }
        let len = usize::try_from(declared).map_err(|_| CheckpointError::EntryTooLarge {
            entry: name.clone(),
            size: declared,
            limit: usize::MAX as u64,
        })?;
        let mut buf = Vec::new();
        buf.try_reserve_exact(len)
            .map_err(|_| CheckpointError::OutOfMemory {
                what: format!("zip entry {name:?}"),
                bytes: declared,
            })?;
        buf.resize(len, 0);
        let read_err = |source| CheckpointError::EntryRead {
            entry: name.clone(),
            source,
        };
        let mut done = 0usize;
        while done < len {
            let end = (done + CHUNK).min(len);
            let n = entry.read(&mut buf[done..end]).map_err(read_err)?;
            if n == 0 {
                return Err(CheckpointError::EntrySizeMismatch {
                    entry: name,
                    declared,
                    actual: Some(done as u64),
                });
            }
            done += n;
            progress(done as u64);
        }
        let mut probe = [0u8; 1];
        if entry.read(&mut probe).map_err(read_err)? != 0 {
            return Err(CheckpointError::EntrySizeMismatch {
                entry: name,
                declared,
                actual: None,
            });
        }
        Ok(Some(buf))
    }
}

/// The folder holding `data.pkl`, with a trailing slash. A `data.pkl` at the archive's top level
/// (no folder) is accepted too, as an empty root.
fn find_root<'a>(names: impl Iterator<Item = &'a str>) -> Result<String, CheckpointError> {
    let mut count = 0usize;
    let mut roots: Vec<String> = Vec::new();
    for name in names {
        count += 1;
        let root = match name.strip_suffix("data.pkl") {
            Some("") => "",
            Some(dir) if dir.ends_with('/') && !dir[..dir.len() - 1].contains('/') => dir,
            _ => continue,
        };
        if !roots.iter().any(|r| r == root) {
            roots.push(root.to_string());
        }
    }
    match roots.len() {
        0 => Err(CheckpointError::MissingDataPkl { entries: count }),
        1 => Ok(roots.remove(0)),
        _ => Err(CheckpointError::AmbiguousRoot { roots }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn root_is_the_folder_holding_data_pkl_whatever_its_name() {
        let names = ["ema_1/.format_version", "ema_1/data.pkl", "ema_1/data/0"];
        assert_eq!(find_root(names.into_iter()).unwrap(), "ema_1/");
        assert_eq!(find_root(["data.pkl"].into_iter()).unwrap(), "");
    }

    #[test]
    fn nested_or_missing_data_pkl_is_not_a_root() {
        let err = find_root(["a/b/data.pkl", "a/xdata.pkl"].into_iter()).unwrap_err();
        assert!(matches!(
            err,
            CheckpointError::MissingDataPkl { entries: 2 }
        ));
        let err = find_root(["a/data.pkl", "b/data.pkl"].into_iter()).unwrap_err();
        assert!(matches!(err, CheckpointError::AmbiguousRoot { roots } if roots.len() == 2));
    }
}
