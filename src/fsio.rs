//! Crash-safe file writes. Every file the library and `fpv` write goes through [`atomic_write`]
//! (bytes) or [`atomic_write_with`] (an encoder that needs a path): the data goes to a temporary
//! file in the same directory, is synced, and is renamed over the target, so a crash, a kill or a
//! full disk leaves the old file or the new one, never a mix. [`write_set`] does the same for a
//! group of files that must change together (a checkpoint), with a commit record written last.
//!
//! `FPV_FSYNC=0` skips the syncs: a killed process still leaves whole files (the rename is what
//! makes a write atomic), but a power loss may not. The tests set it, because on a machine busy
//! writing other files one sync can wait for a minute.
//!
//! [`fault_point`] is a test hook: with `FPV_FAULT_PAUSE=<name>` and `FPV_FAULT_MARKER=<file>` in
//! the environment the process creates the marker at the named point and waits until it is
//! deleted, so a test can kill it there deterministically (`tests/faults.rs`).

use std::io::Write;
use std::path::{Path, PathBuf};

/// The name of the commit record [`write_set`] writes in the directory of a file set.
pub const SET_COMMIT: &str = ".set-commit.json";

/// `e` with the path (and what was being done) in its message; the kind is kept.
fn ctx(e: std::io::Error, what: &str, path: &Path) -> std::io::Error {
    std::io::Error::new(e.kind(), format!("{what} {}: {e}", path.display()))
}

fn parent_dir(path: &Path) -> &Path {
    path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."))
}

/// The temporary sibling a write of `path` goes to first: `.<stem>.tmp-<pid>.<ext>`, in the same
/// directory (so the rename cannot cross file systems) and with the same extension (encoders
/// such as the PNG and GIF writers pick the format from it).
pub fn temp_path(path: &Path) -> PathBuf {
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "file".into());
    let name = match path.extension() {
        Some(ext) => format!(".{stem}.tmp-{}.{}", std::process::id(), ext.to_string_lossy()),
        None => format!(".{stem}.tmp-{}", std::process::id()),
    };
    parent_dir(path).join(name)
}

/// Whether writes are synced to the disk (`FPV_FSYNC=0` turns it off; see the module doc).
fn fsync_on() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("FPV_FSYNC").map_or(true, |v| v.trim() != "0"))
}

/// Syncs the file `f` to the disk (unless `FPV_FSYNC=0`).
pub fn sync_file(f: &std::fs::File) -> std::io::Result<()> {
    if fsync_on() {
        f.sync_all()?;
    }
    Ok(())
}

/// Syncs the directory `dir` so that a rename inside it survives a power loss (best effort: not
/// every platform can open a directory).
fn sync_dir(dir: &Path) {
    if !fsync_on() {
        return;
    }
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

/// Writes `bytes` to `path` atomically: temporary sibling, fsync, rename, fsync of the directory.
/// On any error the temporary file is removed and `path` is unchanged.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    atomic_write_with(path, |tmp| {
        let mut f = std::fs::File::create(tmp)?;
        f.write_all(bytes)?;
        Ok(())
    })
}

/// Like [`atomic_write`] for writers that need a path: `write` creates the file at the path it is
/// given (a temporary sibling of `path`, see [`temp_path`]); it is then synced and renamed over
/// `path`. On any error the temporary file is removed and `path` is unchanged.
pub fn atomic_write_with<F>(path: &Path, write: F) -> std::io::Result<()>
where
    F: FnOnce(&Path) -> std::io::Result<()>,
{
    let dir = parent_dir(path);
    std::fs::create_dir_all(dir).map_err(|e| ctx(e, "creating", dir))?;
    let tmp = temp_path(path);
    let result = write(&tmp).map_err(|e| ctx(e, "writing", &tmp)).and_then(|()| persist(&tmp, path));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Makes a finished temporary file `tmp` the file `path`: fsync of the data, rename over `path`,
/// fsync of the directory. For files that are built in place under a temporary name (the HDF5
/// `.partial` of a collection).
pub fn persist(tmp: &Path, path: &Path) -> std::io::Result<()> {
    if fsync_on() {
        std::fs::OpenOptions::new().read(true).write(true).open(tmp).and_then(|f| f.sync_all()).map_err(|e| ctx(e, "syncing", tmp))?;
    }
    std::fs::rename(tmp, path).map_err(|e| ctx(e, &format!("renaming {} to", tmp.display()), path))?;
    sync_dir(parent_dir(path));
    Ok(())
}

/// The staged copy of `name` in `dir` while a [`write_set`] is under way.
fn staged(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!(".{name}.staged"))
}

/// Writes the files `files` (name in `dir`, bytes) so that they change together: every file is
/// written and synced under a staged name, then the commit record [`SET_COMMIT`] is written
/// (atomically), then the staged files are renamed over their targets and the record removed.
/// A crash before the record leaves the old set (the staged files are dropped by
/// [`recover_set`]); a crash after it leaves a set that [`recover_set`] completes. On an error
/// before the commit (a full disk) the staged files are removed and the old set is untouched.
pub fn write_set(dir: &Path, files: &[(&str, &[u8])]) -> std::io::Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| ctx(e, "creating", dir))?;
    let stage_all = || -> std::io::Result<()> {
        for (name, bytes) in files {
            let p = staged(dir, name);
            let mut f = std::fs::File::create(&p).map_err(|e| ctx(e, "creating", &p))?;
            f.write_all(bytes).and_then(|()| sync_file(&f)).map_err(|e| ctx(e, "writing", &p))?;
        }
        fault_point("set:staged");
        let names: Vec<&str> = files.iter().map(|(n, _)| *n).collect();
        let record = serde_json::to_vec(&names).expect("a list of names serialises");
        atomic_write(&dir.join(SET_COMMIT), &record)
    };
    if let Err(e) = stage_all() {
        for (name, _) in files {
            let _ = std::fs::remove_file(staged(dir, name));
        }
        return Err(e);
    }
    fault_point("set:committed");
    finish_set(dir)
}

/// Renames the staged files named by the commit record over their targets and removes the
/// record (the second half of [`write_set`]; also what [`recover_set`] does after a crash).
fn finish_set(dir: &Path) -> std::io::Result<()> {
    let record_path = dir.join(SET_COMMIT);
    let text = std::fs::read(&record_path).map_err(|e| ctx(e, "reading", &record_path))?;
    let names: Vec<String> = serde_json::from_slice(&text)
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, format!("{}: not a list of file names: {e}", record_path.display())))?;
    for (i, name) in names.iter().enumerate() {
        let from = staged(dir, name);
        // A file renamed before a crash has no staged copy any more.
        if from.exists() {
            std::fs::rename(&from, dir.join(name)).map_err(|e| ctx(e, &format!("renaming {} to", from.display()), &dir.join(name)))?;
        }
        if i == 0 {
            fault_point("set:renamed-one");
        }
    }
    sync_dir(dir);
    std::fs::remove_file(&record_path).map_err(|e| ctx(e, "removing", &record_path))?;
    sync_dir(dir);
    Ok(())
}

/// What [`recover_set`] found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Recovery {
    /// No interrupted [`write_set`].
    Clean,
    /// A set was committed but not all renamed: it was completed.
    Completed,
    /// A set was staged but not committed: the staged files were removed (the old set stands).
    RolledBack,
}

/// Brings `dir` to a whole set after a crash inside [`write_set`] of `names`: completes a
/// committed set, or removes the staged files of an uncommitted one. Call it before reading.
pub fn recover_set(dir: &Path, names: &[&str]) -> std::io::Result<Recovery> {
    if dir.join(SET_COMMIT).exists() {
        finish_set(dir)?;
        return Ok(Recovery::Completed);
    }
    let mut any = false;
    for name in names {
        let p = staged(dir, name);
        if p.exists() {
            std::fs::remove_file(&p).map_err(|e| ctx(e, "removing", &p))?;
            any = true;
        }
    }
    Ok(if any { Recovery::RolledBack } else { Recovery::Clean })
}

/// Test hook (see the module doc): when `FPV_FAULT_PAUSE` names this point (`name`, or `name#k`
/// for its k-th passage in this process), creates the file `FPV_FAULT_MARKER` and waits until it
/// is deleted. Does nothing otherwise.
pub fn fault_point(name: &str) {
    static HITS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let Ok(want) = std::env::var("FPV_FAULT_PAUSE") else { return };
    let (want_name, nth) = match want.split_once('#') {
        Some((n, k)) => (n, k.parse::<usize>().unwrap_or(1)),
        None => (want.as_str(), 1),
    };
    if want_name != name || HITS.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1 != nth {
        return;
    }
    let Ok(marker) = std::env::var("FPV_FAULT_MARKER") else { return };
    let marker = PathBuf::from(marker);
    if std::fs::write(&marker, name).is_err() {
        return;
    }
    while marker.exists() {
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmpdir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("fpvnet-fsio-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn listing(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        v.sort();
        v
    }

    #[test]
    fn atomic_write_replaces_and_leaves_no_temporary() {
        let d = tmpdir("aw");
        let p = d.join("a.json");
        atomic_write(&p, b"one").unwrap();
        atomic_write(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        assert_eq!(listing(&d), ["a.json"]);
        // A failing writer leaves the old file and no temporary.
        let e = atomic_write_with(&p, |tmp| {
            std::fs::write(tmp, b"half")?;
            Err(std::io::Error::other("disk full"))
        })
        .unwrap_err();
        assert!(e.to_string().contains("disk full") && e.to_string().contains(".a.tmp-"), "{e}");
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        assert_eq!(listing(&d), ["a.json"]);
        assert!(temp_path(&p).to_string_lossy().ends_with(".json"), "the extension is kept for encoders");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_set_is_completed_or_rolled_back_never_mixed() {
        let d = tmpdir("set");
        write_set(&d, &[("a", b"a1"), ("b", b"b1")]).unwrap();
        assert_eq!(listing(&d), ["a", "b"]);
        // Crash after staging, before the commit record: the old set stands.
        std::fs::write(staged(&d, "a"), b"a2").unwrap();
        std::fs::write(staged(&d, "b"), b"b2").unwrap();
        assert_eq!(recover_set(&d, &["a", "b"]).unwrap(), Recovery::RolledBack);
        assert_eq!((std::fs::read(d.join("a")).unwrap(), std::fs::read(d.join("b")).unwrap()), (b"a1".to_vec(), b"b1".to_vec()));
        assert_eq!(listing(&d), ["a", "b"]);
        // Crash after the commit and one rename: the new set is completed.
        std::fs::write(d.join("a"), b"a3").unwrap();
        std::fs::write(staged(&d, "b"), b"b3").unwrap();
        std::fs::write(d.join(SET_COMMIT), br#"["a","b"]"#).unwrap();
        assert_eq!(recover_set(&d, &["a", "b"]).unwrap(), Recovery::Completed);
        assert_eq!((std::fs::read(d.join("a")).unwrap(), std::fs::read(d.join("b")).unwrap()), (b"a3".to_vec(), b"b3".to_vec()));
        assert_eq!(listing(&d), ["a", "b"]);
        assert_eq!(recover_set(&d, &["a", "b"]).unwrap(), Recovery::Clean);
        std::fs::remove_dir_all(&d).unwrap();
    }
}
