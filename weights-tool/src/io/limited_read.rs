//! Reading input files with a size limit and only from regular files, so
//! that `/dev/zero`, a FIFO, a directory or a huge sparse file is refused at
//! once instead of filling memory or waiting forever.

use std::fs::{File, Metadata};
use std::io::Read;
use std::path::Path;

use anyhow::{bail, ensure, Context, Result};

/// Largest sub-map or KITTI `.bin` scan: 64 MiB, 4 million points (a KITTI
/// scan is about 2 MB).
pub const MAX_SUBMAP_BYTES: u64 = 64 << 20;
/// Largest PNG or JPEG image: 256 MiB.
pub const MAX_IMAGE_BYTES: u64 = 256 << 20;
/// Largest `.npy` array (a batch of images or clouds): 4 GiB.
pub const MAX_ARRAY_BYTES: u64 = 4 << 30;
/// Largest `poses.csv`: 256 MiB (millions of rows).
pub const MAX_POSES_BYTES: u64 = 256 << 20;
/// Largest `world.json`: 1 MiB.
pub const MAX_WORLD_BYTES: u64 = 1 << 20;
/// Largest model or database blob: 4 GiB.
pub const MAX_BLOB_BYTES: u64 = 4 << 30;
/// Largest checkpoint: 4 GiB (the reference's, with optimiser state, are
/// a few hundred MB).
pub const MAX_CHECKPOINT_BYTES: u64 = 4 << 30;

/// `n` bytes for messages: in GiB, MiB or KiB when a whole number of them.
fn size(n: u64) -> String {
    for (unit, shift) in [("GiB", 30), ("MiB", 20), ("KiB", 10)] {
        if n >= 1 << shift && n.trailing_zeros() >= shift {
            return format!("{} {unit}", n >> shift);
        }
    }
    format!("{n} bytes")
}

/// Fails unless `meta` is that of a regular file.
fn ensure_regular(path: &Path, meta: &Metadata) -> Result<()> {
    if meta.is_file() {
        return Ok(());
    }
    let ft = meta.file_type();
    let kind = if ft.is_dir() {
        "a directory"
    } else {
        #[cfg(unix)]
        {
            use std::os::unix::fs::FileTypeExt;
            if ft.is_fifo() {
                "a FIFO"
            } else if ft.is_char_device() {
                "a character device"
            } else if ft.is_block_device() {
                "a block device"
            } else if ft.is_socket() {
                "a socket"
            } else {
                "not a regular file"
            }
        }
        #[cfg(not(unix))]
        "not a regular file"
    };
    bail!(
        "{}: {kind}; expected a regular file (or a symlink to one)",
        path.display()
    )
}

/// Opens `path` for reading, without waiting if it is a FIFO.
fn open(path: &Path) -> std::io::Result<File> {
    let mut options = std::fs::OpenOptions::new();
    options.read(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.custom_flags(libc::O_NONBLOCK);
    }
    options.open(path)
}

/// Reads the file at `path`, which must be a regular file (a symlink is
/// followed; its target must be one) of at most `max_bytes` bytes. The size
/// is checked before reading, and at most `max_bytes + 1` bytes are read, so
/// a file that grows meanwhile is refused too.
pub fn read_limited(path: &Path, max_bytes: u64) -> Result<Vec<u8>> {
    let reading = || format!("reading {}", path.display());
    // Checked before opening too: opening a device can have effects.
    ensure_regular(path, &std::fs::metadata(path).with_context(reading)?)?;
    let file = open(path).with_context(reading)?;
    let meta = file.metadata().with_context(reading)?;
    ensure_regular(path, &meta)?;
    ensure!(
        meta.len() <= max_bytes,
        "{}: {} bytes, more than the limit of {} for this input",
        path.display(),
        meta.len(),
        size(max_bytes)
    );
    let mut bytes = Vec::new();
    let len = usize::try_from(meta.len()).ok();
    len.and_then(|n| bytes.try_reserve_exact(n).ok())
        .with_context(|| format!("{}: no memory for {} bytes", path.display(), meta.len()))?;
    file.take(max_bytes.saturating_add(1))
        .read_to_end(&mut bytes)
        .with_context(reading)?;
    ensure!(
        bytes.len() as u64 <= max_bytes,
        "{}: grew past the limit of {} while being read",
        path.display(),
        size(max_bytes)
    );
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    /// `read_limited(path, max)` run on a thread: fails the test rather
    /// than hanging if the read blocks.
    fn read_soon(path: &Path, max: u64) -> Result<Vec<u8>> {
        let path = path.to_path_buf();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || tx.send(read_limited(&path, max)));
        rx.recv_timeout(Duration::from_secs(10))
            .expect("read_limited blocked")
    }

    fn err(r: Result<Vec<u8>>) -> String {
        format!("{:#}", r.expect_err("expected an error"))
    }

    #[test]
    fn reads_a_regular_file_up_to_the_limit() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f");
        std::fs::write(&p, b"0123456789").unwrap();
        assert_eq!(read_soon(&p, 10).unwrap(), b"0123456789");
        assert_eq!(read_soon(&p, 100).unwrap(), b"0123456789");
        let e = err(read_soon(&p, 9));
        assert!(
            e.contains("10 bytes, more than the limit of 9 bytes"),
            "{e}"
        );
        std::fs::write(&p, b"").unwrap();
        assert_eq!(read_soon(&p, 0).unwrap(), b"");
        let e = err(read_soon(&dir.path().join("missing"), 10));
        assert!(e.contains("reading") && e.contains("missing"), "{e}");
    }

    #[test]
    fn refuses_a_directory() {
        let dir = tempfile::tempdir().unwrap();
        let e = err(read_soon(dir.path(), 1 << 20));
        assert!(e.contains("a directory; expected a regular file"), "{e}");
    }

    #[test]
    fn refuses_a_sparse_file_above_the_limit_without_reading_it() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sparse.bin");
        let f = File::create(&p).unwrap();
        f.set_len(1 << 30).unwrap();
        let e = err(read_soon(&p, MAX_SUBMAP_BYTES));
        assert!(
            e.contains("1073741824 bytes, more than the limit of 64 MiB"),
            "{e}"
        );
    }

    #[cfg(unix)]
    #[test]
    fn refuses_devices_and_follows_symlinks_to_regular_files() {
        let dir = tempfile::tempdir().unwrap();
        let zero = Path::new("/dev/zero");
        if zero.exists() {
            let e = err(read_soon(zero, 1 << 20));
            assert!(e.contains("a character device"), "{e}");
            let link = dir.path().join("zero.bin");
            std::os::unix::fs::symlink(zero, &link).unwrap();
            let e = err(read_soon(&link, 1 << 20));
            assert!(e.contains("zero.bin: a character device"), "{e}");
        }
        let target = dir.path().join("target");
        std::fs::write(&target, b"abc").unwrap();
        let link = dir.path().join("link");
        std::os::unix::fs::symlink(&target, &link).unwrap();
        assert_eq!(read_soon(&link, 3).unwrap(), b"abc");
    }

    #[cfg(unix)]
    #[test]
    fn refuses_a_fifo_without_waiting() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("fifo");
        match std::process::Command::new("mkfifo").arg(&fifo).status() {
            Ok(s) if s.success() => {}
            _ => {
                eprintln!("skipped: mkfifo is not available");
                return;
            }
        }
        let e = err(read_soon(&fifo, 1 << 20));
        assert!(e.contains("a FIFO"), "{e}");
        // Opening it, as `read_limited` does after its first check, does not
        // wait for a writer either.
        let opened = open(&fifo).unwrap();
        let e = ensure_regular(&fifo, &opened.metadata().unwrap()).unwrap_err();
        assert!(e.to_string().contains("a FIFO"), "{e}");
    }

    #[test]
    fn sizes_are_readable() {
        assert_eq!(size(64 << 20), "64 MiB");
        assert_eq!(size(4 << 30), "4 GiB");
        assert_eq!(size(1 << 10), "1 KiB");
        assert_eq!(size(1000), "1000 bytes");
        assert_eq!(size(0), "0 bytes");
    }
}
