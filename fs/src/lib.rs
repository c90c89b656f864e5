//! Files written atomically, for everything cogmap writes to disk whole (houses, checkpoints,
//! dataset shards and manifests, pictures, reports): a reader sees the old file or the new one,
//! never a half-written one, and a crash leaves the old one in place.

use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` atomically: a uniquely named temporary file `.{name}.XXXXXX.tmp` in
/// the same directory, written, synced to disk, then renamed over `path`. On failure the temporary
/// file is removed and `path` is left as it was. Any number of writers, in one process or several,
/// may write the same path at once: each succeeds and the last rename wins. The file gets the
/// permissions `File::create` would give it (0o666 less the umask), not the temporary file's
/// owner-only ones.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let prefix = format!(".{name}.");
    let mut builder = tempfile::Builder::new();
    builder.prefix(&prefix).suffix(".tmp");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        builder.permissions(std::fs::Permissions::from_mode(0o666));
    }
    let mut tmp = builder.tempfile_in(dir)?;
    tmp.write_all(bytes)?;
    tmp.as_file().sync_all()?;
    tmp.persist(path).map_err(|e| e.error)?;
    Ok(())
}

/// Whether `name` is the name of one of [`write_atomic`]'s temporary files (left behind only when
/// a process dies while writing).
pub fn is_temp_name(name: &str) -> bool {
    name.starts_with('.') && name.ends_with(".tmp")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> =
            std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        names.sort();
        names
    }

    #[test]
    fn writes_and_replaces_a_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.json");
        write_atomic(&path, b"old").unwrap();
        write_atomic(&path, b"new contents").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new contents");
        assert_eq!(names(dir.path()), ["a.json"]);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            // readable by others as a plain `File::create` under the usual umasks
            let created = dir.path().join("plain");
            std::fs::write(&created, b"x").unwrap();
            let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode(&path), mode(&created));
        }
    }

    #[test]
    fn concurrent_writers_in_one_process_all_succeed_and_leave_one_whole_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("shared.bin");
        let contents: Vec<Vec<u8>> = (0..4u8).map(|k| vec![k; 256 * 1024 + usize::from(k)]).collect();
        std::thread::scope(|s| {
            for c in &contents {
                let path = &path;
                s.spawn(move || {
                    for _ in 0..20 {
                        write_atomic(path, c).unwrap();
                    }
                });
            }
        });
        let found = std::fs::read(&path).unwrap();
        assert!(contents.contains(&found), "a whole file of one writer ({} bytes)", found.len());
        assert_eq!(names(dir.path()), ["shared.bin"], "no temporary file left");
    }

    #[test]
    fn a_failed_write_leaves_the_old_file_and_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("keep.txt");
        write_atomic(&path, b"old").unwrap();
        assert!(write_atomic(&dir.path().join("no-such-dir").join("x"), b"new").is_err());
        // the rename fails: the target is a non-empty directory
        let target = dir.path().join("target");
        std::fs::create_dir(&target).unwrap();
        std::fs::write(target.join("inside"), b"x").unwrap();
        assert!(write_atomic(&target, b"new").is_err());
        assert_eq!(names(dir.path()), ["keep.txt", "target"]);
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
    }

    #[test]
    fn temporary_names_are_recognised() {
        assert!(is_temp_name(".shard-000002.safetensors.Ab3xYz.tmp"));
        assert!(!is_temp_name("shard-000002.safetensors"));
        assert!(!is_temp_name(".hidden"));
    }
}
