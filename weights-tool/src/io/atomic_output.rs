//! Writing outputs atomically: each output goes to a temporary file in its
//! own folder and is renamed into place only when every output of the
//! command has been written, so a failure leaves the old files untouched and
//! no half-written ones behind. An output that is also an input is refused.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use tempfile::NamedTempFile;

/// The outputs of one command, written but not yet in place.
pub struct Outputs {
    inputs: Vec<PathBuf>,
    pending: Vec<(NamedTempFile, PathBuf)>,
}

/// Whether `a` and `b` name the same existing file.
fn same_file(a: &Path, b: &Path) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

impl Outputs {
    /// Outputs of a command that reads `inputs`.
    pub fn new(inputs: &[&Path]) -> Self {
        Outputs {
            inputs: inputs.iter().map(|p| p.to_path_buf()).collect(),
            pending: Vec::new(),
        }
    }

    /// Refuses a `path` that is one of the inputs or an earlier output (as
    /// [`Outputs::add`] does), before the work that makes the output.
    pub fn check(&self, path: &Path) -> Result<()> {
        // A path that does not exist names no input.
        if let Ok(target) = std::fs::canonicalize(path) {
            let input = self
                .inputs
                .iter()
                .find(|i| std::fs::canonicalize(i).is_ok_and(|i| i == target));
            if let Some(input) = input {
                bail!(
                    "output {} is also an input ({}); refusing to overwrite it",
                    path.display(),
                    input.display()
                );
            }
        }
        if self
            .pending
            .iter()
            .any(|(_, p)| p == path || same_file(p, path))
        {
            bail!("{} is given as two outputs", path.display());
        }
        Ok(())
    }

    /// Writes `bytes` to a temporary file next to `path`; refuses a `path`
    /// that is one of the inputs or an earlier output.
    pub fn add(&mut self, path: &Path, bytes: impl AsRef<[u8]>) -> Result<()> {
        self.check(path)?;
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        let mut tmp = NamedTempFile::new_in(dir)
            .with_context(|| format!("creating a temporary file for {}", path.display()))?;
        tmp.write_all(bytes.as_ref())
            .and_then(|()| tmp.as_file().sync_all())
            .with_context(|| format!("writing {}", path.display()))?;
        self.pending.push((tmp, path.to_path_buf()));
        Ok(())
    }

    /// Renames every output into place.
    pub fn commit(self) -> Result<()> {
        for (tmp, path) in self.pending {
            tmp.persist(&path)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outputs_appear_only_on_commit_and_never_over_an_input() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b, input) = (
            dir.path().join("a"),
            dir.path().join("b"),
            dir.path().join("in"),
        );
        std::fs::write(&a, b"old").unwrap();
        std::fs::write(&input, b"input").unwrap();
        let mut out = Outputs::new(&[&input]);
        out.add(&a, b"new").unwrap();
        out.add(&b, b"bbb").unwrap();
        assert_eq!(std::fs::read(&a).unwrap(), b"old");
        assert!(!b.exists());
        out.commit().unwrap();
        assert_eq!(std::fs::read(&a).unwrap(), b"new");
        assert_eq!(std::fs::read(&b).unwrap(), b"bbb");

        // Dropped without commit: nothing changes, no temporary file is left.
        let mut out = Outputs::new(&[&input]);
        out.add(&a, b"lost").unwrap();
        assert!(out.add(&dir.path().join("no/such/dir/x"), b"x").is_err());
        drop(out);
        assert_eq!(std::fs::read(&a).unwrap(), b"new");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 3);

        let mut out = Outputs::new(&[&input]);
        let err = out.check(&dir.path().join("./in")).unwrap_err();
        assert!(format!("{err}").contains("is also an input"), "{err}");
        out.check(&a).unwrap();
        let err = out.add(&dir.path().join("./in"), b"x").unwrap_err();
        assert!(format!("{err}").contains("is also an input"), "{err}");
        assert_eq!(std::fs::read(&input).unwrap(), b"input");
        out.add(&a, b"1").unwrap();
        assert!(out.add(&a, b"2").is_err());
    }
}
