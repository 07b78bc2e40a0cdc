//! The active episode on disk, so that a role the supervisor restarts mid-episode rejoins it: the
//! matcher writes it when an episode starts and removes it when it stops; a restarted matcher
//! starts the episode again on its demos, a restarted planner or policy takes up its id. The
//! supervisor removes it when the daemon starts: a daemon that starts again never resumes an
//! episode nobody asked for. Beside it, each ended episode's outcome
//! (`outcomes/episode-<id>.json`, [`EpisodeOutcome`]), which the sim role writes.

use std::path::{Path, PathBuf};

use anyhow::Context;
use matching_sim::outcome::EpisodeOutcome;

/// The running episode: its id and the demos it runs on.
#[derive(Debug, Clone, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
pub struct ActiveEpisode {
    /// The episode's id.
    pub episode_id: u64,
    /// Its demos' ids.
    pub demo_ids: Vec<u64>,
}

/// The file of the active episode under `data_dir`.
pub fn episode_path(data_dir: &Path) -> PathBuf {
    data_dir.join("active-episode.json")
}

/// Writes `episode` as the active one (atomically: a reader sees the old file or the new one).
pub fn persist(data_dir: &Path, episode: &ActiveEpisode) -> anyhow::Result<()> {
    write_atomically(&episode_path(data_dir), episode)
}

/// Writes `value` as JSON to `path` through a partial file renamed into place, creating its
/// folder.
fn write_atomically(path: &Path, value: &impl serde::Serialize) -> anyhow::Result<()> {
    let partial = path.with_extension("json.partial");
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(&partial, serde_json::to_vec(value)?)
        .with_context(|| format!("writing {}", partial.display()))?;
    std::fs::rename(&partial, path).with_context(|| format!("renaming to {}", path.display()))
}

/// The file of episode `episode_id`'s outcome under `data_dir` (written by the sim role when the
/// episode ends).
pub fn outcome_path(data_dir: &Path, episode_id: u64) -> PathBuf {
    outcomes_dir(data_dir).join(format!("episode-{episode_id}.json"))
}

/// The folder of the episode outcomes under `data_dir`.
fn outcomes_dir(data_dir: &Path) -> PathBuf {
    data_dir.join("outcomes")
}

/// Writes what episode `episode_id` did (atomically).
pub fn persist_outcome(
    data_dir: &Path,
    episode_id: u64,
    outcome: &EpisodeOutcome,
) -> anyhow::Result<()> {
    write_atomically(&outcome_path(data_dir, episode_id), outcome)
}

/// Episode `episode_id`'s outcome, once the sim role has written it.
pub fn load_outcome(data_dir: &Path, episode_id: u64) -> Option<EpisodeOutcome> {
    read_outcome(&outcome_path(data_dir, episode_id))
}

/// The outcome file at `path`; an unreadable one counts as none (and says so).
fn read_outcome(path: &Path) -> Option<EpisodeOutcome> {
    let text = std::fs::read(path).ok()?;
    serde_json::from_slice(&text)
        .inspect_err(|e| tracing::warn!("ignoring {}: {e}", path.display()))
        .ok()
}

/// Every episode outcome written under `data_dir`, by episode id (other files there are
/// skipped).
pub fn outcomes(data_dir: &Path) -> anyhow::Result<Vec<(u64, EpisodeOutcome)>> {
    let dir = outcomes_dir(data_dir);
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Ok(Vec::new());
    };
    let mut found = Vec::new();
    for entry in entries {
        let path = entry
            .with_context(|| format!("listing {}", dir.display()))?
            .path();
        let id = path
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_prefix("episode-")?.strip_suffix(".json"))
            .and_then(|id| id.parse::<u64>().ok());
        if let Some(id) = id
            && path == outcome_path(data_dir, id)
            && let Some(outcome) = read_outcome(&path)
        {
            found.push((id, outcome));
        }
    }
    found.sort_by_key(|(id, _)| *id);
    Ok(found)
}

/// Removes the active episode (none is running).
pub fn clear(data_dir: &Path) -> anyhow::Result<()> {
    let path = episode_path(data_dir);
    match std::fs::remove_file(&path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            Err(e).with_context(|| format!("removing {}", path.display()))
        }
        _ => Ok(()),
    }
}

/// The active episode, if one is running; an unreadable file counts as none (and says so).
pub fn load(data_dir: &Path) -> Option<ActiveEpisode> {
    let path = episode_path(data_dir);
    let text = std::fs::read(&path).ok()?;
    serde_json::from_slice(&text)
        .inspect_err(|e| tracing::warn!("ignoring {}: {e}", path.display()))
        .ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_episode_persists_until_cleared_and_garbage_is_none() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(load(dir.path()), None);
        let episode = ActiveEpisode {
            episode_id: 7,
            demo_ids: vec![7, 7 + (1 << 32)],
        };
        persist(dir.path(), &episode).unwrap();
        assert_eq!(load(dir.path()), Some(episode));
        clear(dir.path()).unwrap();
        assert_eq!(load(dir.path()), None);
        clear(dir.path()).unwrap();
        std::fs::write(episode_path(dir.path()), b"{\"episode_id\": ").unwrap();
        assert_eq!(load(dir.path()), None);
    }

    #[test]
    fn an_outcome_is_read_back_once_written_and_garbage_is_none() {
        use matching_sim::outcome::FailureClass;
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(load_outcome(dir.path(), 3), None);
        let outcome = EpisodeOutcome {
            class: FailureClass::Dithering,
            steps: 4000,
            gripper_changes: 2,
            expert_gripper_changes: 2,
            grasped: vec![0],
            expert_grasped: vec![0],
            moved: vec![0],
            expert_moved: vec![0],
            late_path_m: 2.5,
            late_net_m: 0.01,
            late_hold_share: 0.0,
        };
        assert!(outcomes(dir.path()).unwrap().is_empty());
        persist_outcome(dir.path(), 3, &outcome).unwrap();
        assert_eq!(load_outcome(dir.path(), 3), Some(outcome.clone()));
        assert_eq!(load_outcome(dir.path(), 4), None);
        std::fs::write(outcome_path(dir.path(), 4), b"{\"class\": 3").unwrap();
        assert_eq!(load_outcome(dir.path(), 4), None);
        persist_outcome(dir.path(), 12, &outcome).unwrap();
        std::fs::write(dir.path().join("outcomes/notes.txt"), b"x").unwrap();
        // By id; the garbage file and the foreign one are skipped.
        assert_eq!(
            outcomes(dir.path()).unwrap(),
            vec![(3, outcome.clone()), (12, outcome)]
        );
    }
}
