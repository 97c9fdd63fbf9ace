//! The server's SQLite database (`<data>/ckm.sqlite`, WAL mode): one row per calibration, job, live
//! session and depth map. Files (profiles, results) live beside it; a row's state says `done` only after its file is in place.

use std::path::Path;
use std::sync::Mutex;

use rusqlite::{params, Connection, OptionalExtension, ToSql};
use serde::Serialize;

use super::error::ApiError;

/// State of a calibration or job.
pub mod state {
    /// Accepted, waiting for a worker.
    pub const QUEUED: &str = "queued";
    /// A worker is processing it.
    pub const RUNNING: &str = "running";
    /// Finished; its profile or result file is in place.
    pub const DONE: &str = "done";
    /// Failed (see `error`).
    pub const FAILED: &str = "failed";
    /// Cancelled by `DELETE`.
    pub const CANCELLED: &str = "cancelled";
    /// A live session that accepts frames.
    pub const OPEN: &str = "open";
    /// A live session closed by `DELETE` (its table became a job result).
    pub const CLOSED: &str = "closed";
}

/// Error text recorded for work that was running or queued when the server stopped.
pub const INTERRUPTED: &str = "interrupted";

/// A calibration row.
#[derive(Debug, Clone, Serialize)]
pub struct CalibrationRow {
    /// Server-generated UUID.
    pub id: String,
    /// queued | running | done | failed.
    pub state: String,
    /// Error message when failed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// Creation time (Unix s).
    pub created_unix_s: i64,
    /// Uploaded file name, if given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub source_name: Option<String>,
    /// The calibration summary (JSON) when done.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub summary: Option<serde_json::Value>,
}

/// A job row (localisation of an uploaded movie, or the table of a closed live session).
#[derive(Debug, Clone, Serialize)]
pub struct JobRow {
    /// Server-generated UUID.
    pub id: String,
    /// `job` (uploaded movie) or `session` (closed live session).
    pub kind: String,
    /// Calibration used.
    pub calibration_id: String,
    /// queued | running | done | failed | cancelled.
    pub state: String,
    /// Error message when failed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// Frames localised so far.
    pub frames_done: i64,
    /// Frames to localise (after the frame range).
    pub frames_total: i64,
    /// Localisations found (final when done).
    pub localizations: i64,
    /// Localisation options (JSON).
    pub params: serde_json::Value,
    /// Creation time (Unix s).
    pub created_unix_s: i64,
}

/// A live-session row.
#[derive(Debug, Clone, Serialize)]
pub struct SessionRow {
    /// Server-generated UUID.
    pub id: String,
    /// Calibration used.
    pub calibration_id: String,
    /// open | closed | failed.
    pub state: String,
    /// Frames received.
    pub frames: i64,
    /// Localisations found.
    pub localizations: i64,
    /// Job holding the table after close.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub job_id: Option<String>,
    /// Creation time (Unix s).
    pub created_unix_s: i64,
}

/// A depth-map row (`POST /v1/depthmaps`).
#[derive(Debug, Clone, Serialize)]
pub struct DepthmapRow {
    /// Server-generated UUID.
    pub id: String,
    /// Calibration used.
    pub calibration_id: String,
    /// queued | running | done | failed.
    pub state: String,
    /// Error message when failed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// Request options (JSON).
    pub params: serde_json::Value,
    /// The run's `summary.json` when done.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub summary: Option<serde_json::Value>,
    /// Creation time (Unix s).
    pub created_unix_s: i64,
}

/// A job to insert ([`Db::insert_job`]).
#[derive(Debug, Clone, Copy)]
pub struct NewJob<'a> {
    /// Server-generated UUID.
    pub id: &'a str,
    /// `job` (uploaded movie) or `session` (closed live session).
    pub kind: &'a str,
    /// Calibration used.
    pub calibration_id: &'a str,
    /// Initial state: `queued`, or `done` for a closed session's table (then every frame counts as done).
    pub state: &'a str,
    /// Frames to localise (after the frame range).
    pub frames_total: i64,
    /// Localisations found so far.
    pub localizations: i64,
    /// Localisation options (JSON text).
    pub params_json: &'a str,
}

/// The database handle (one connection behind a mutex; every statement is short).
pub struct Db {
    conn: Mutex<Connection>,
}

fn now() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0)
}

fn json_or_null(s: Option<String>) -> Option<serde_json::Value> {
    s.and_then(|t| serde_json::from_str(&t).ok())
}

impl Db {
    /// Open (or create) the database at `path`, in WAL mode, with the schema.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn open(path: &Path) -> Result<Self, ApiError> {
        let conn = Connection::open(path)?;
        conn.pragma_update(None, "journal_mode", "WAL")?;
        conn.pragma_update(None, "synchronous", "NORMAL")?;
        conn.busy_timeout(std::time::Duration::from_secs(5))?;
        conn.execute_batch(
            "CREATE TABLE IF NOT EXISTS calibrations (
                id TEXT PRIMARY KEY, state TEXT NOT NULL, error TEXT, created_unix_s INTEGER NOT NULL,
                source_name TEXT, summary TEXT);
             CREATE TABLE IF NOT EXISTS jobs (
                id TEXT PRIMARY KEY, kind TEXT NOT NULL, calibration_id TEXT NOT NULL, state TEXT NOT NULL,
                error TEXT, frames_done INTEGER NOT NULL DEFAULT 0, frames_total INTEGER NOT NULL DEFAULT 0,
                localizations INTEGER NOT NULL DEFAULT 0, params TEXT NOT NULL, created_unix_s INTEGER NOT NULL);
             CREATE TABLE IF NOT EXISTS sessions (
                id TEXT PRIMARY KEY, calibration_id TEXT NOT NULL, state TEXT NOT NULL,
                frames INTEGER NOT NULL DEFAULT 0, localizations INTEGER NOT NULL DEFAULT 0, job_id TEXT,
                params TEXT NOT NULL, created_unix_s INTEGER NOT NULL);
             CREATE TABLE IF NOT EXISTS depthmaps (
                id TEXT PRIMARY KEY, calibration_id TEXT NOT NULL, state TEXT NOT NULL, error TEXT,
                params TEXT NOT NULL, summary TEXT, created_unix_s INTEGER NOT NULL);",
        )?;
        Ok(Self {
            conn: Mutex::new(conn),
        })
    }

    fn with<T>(&self, f: impl FnOnce(&Connection) -> rusqlite::Result<T>) -> Result<T, ApiError> {
        let c = self
            .conn
            .lock()
            .map_err(|_| ApiError::Internal("database lock poisoned".into()))?;
        Ok(f(&c)?)
    }

    /// Mark work left queued/running by a previous process as failed ("interrupted") and open sessions as
    /// failed; returns (calibrations, jobs + depth maps, sessions) changed.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn recover(&self) -> Result<(usize, usize, usize), ApiError> {
        self.with(|c| {
            let a = c.execute(
                "UPDATE calibrations SET state='failed', error=?1 WHERE state IN ('queued','running')",
                params![INTERRUPTED],
            )?;
            let b = c.execute(
                "UPDATE jobs SET state='failed', error=?1 WHERE state IN ('queued','running')",
                params![INTERRUPTED],
            )?;
            let d = c.execute(
                "UPDATE depthmaps SET state='failed', error=?1 WHERE state IN ('queued','running')",
                params![INTERRUPTED],
            )?;
            let s = c.execute(
                "UPDATE sessions SET state='failed' WHERE state='open'",
                [],
            )?;
            Ok((a, b + d, s))
        })
    }

    /// Insert a row into `table` with `values` for `columns` and the creation time: the one `INSERT` of
    /// the database (the table and column names are constants of this module, never user input).
    fn insert(&self, table: &str, columns: &[&str], values: &[&dyn ToSql]) -> Result<(), ApiError> {
        debug_assert_eq!(columns.len(), values.len());
        let created = now();
        let mut all: Vec<&dyn ToSql> = values.to_vec();
        all.push(&created);
        let marks: Vec<String> = (1..=all.len()).map(|i| format!("?{i}")).collect();
        let sql = format!(
            "INSERT INTO {table} ({}, created_unix_s) VALUES ({})",
            columns.join(", "),
            marks.join(", ")
        );
        self.with(|c| c.execute(&sql, all.as_slice()).map(drop))
    }

    /// Insert a queued calibration.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn insert_calibration(&self, id: &str, source_name: Option<&str>) -> Result<(), ApiError> {
        self.insert(
            "calibrations",
            &["id", "state", "source_name"],
            params![id, state::QUEUED, source_name],
        )
    }

    /// Insert a calibration that is already `done` (an imported profile, in place) with its summary JSON.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn insert_done_calibration(
        &self,
        id: &str,
        source_name: Option<&str>,
        summary: &str,
    ) -> Result<(), ApiError> {
        self.insert(
            "calibrations",
            &["id", "state", "source_name", "summary"],
            params![id, state::DONE, source_name, summary],
        )
    }

    /// Set the state, error and (if given) summary of row `id` of `table` (calibrations or depth maps).
    fn set_outcome(
        &self,
        table: &str,
        id: &str,
        state: &str,
        error: Option<&str>,
        summary: Option<&str>,
    ) -> Result<(), ApiError> {
        let sql = format!(
            "UPDATE {table} SET state=?2, error=?3, summary=COALESCE(?4, summary) WHERE id=?1"
        );
        self.with(|c| {
            c.execute(&sql, params![id, state, error, summary])
                .map(drop)
        })
    }

    /// Set a calibration's state (and error, summary).
    ///
    /// # Errors
    /// SQLite errors.
    pub fn set_calibration(
        &self,
        id: &str,
        state: &str,
        error: Option<&str>,
        summary: Option<&str>,
    ) -> Result<(), ApiError> {
        self.set_outcome("calibrations", id, state, error, summary)
    }

    /// One calibration.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn calibration(&self, id: &str) -> Result<Option<CalibrationRow>, ApiError> {
        self.with(|c| {
            c.query_row(
                "SELECT id, state, error, created_unix_s, source_name, summary FROM calibrations WHERE id=?1",
                params![id],
                cal_row,
            )
            .optional()
        })
    }

    /// All calibrations, newest first.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn calibrations(&self) -> Result<Vec<CalibrationRow>, ApiError> {
        self.with(|c| {
            let mut st = c.prepare(
                "SELECT id, state, error, created_unix_s, source_name, summary FROM calibrations \
                 ORDER BY created_unix_s DESC, id",
            )?;
            let rows = st.query_map([], cal_row)?;
            rows.collect()
        })
    }

    /// Delete a calibration row; true if it existed.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn delete_calibration(&self, id: &str) -> Result<bool, ApiError> {
        self.with(|c| Ok(c.execute("DELETE FROM calibrations WHERE id=?1", params![id])? > 0))
    }

    /// Insert a job (a `done` job has all its frames done).
    ///
    /// # Errors
    /// SQLite errors.
    pub fn insert_job(&self, job: &NewJob<'_>) -> Result<(), ApiError> {
        let frames_done = if job.state == state::DONE {
            job.frames_total
        } else {
            0
        };
        self.insert(
            "jobs",
            &[
                "id",
                "kind",
                "calibration_id",
                "state",
                "frames_total",
                "frames_done",
                "localizations",
                "params",
            ],
            params![
                job.id,
                job.kind,
                job.calibration_id,
                job.state,
                job.frames_total,
                frames_done,
                job.localizations,
                job.params_json
            ],
        )
    }

    /// Update a job's state, counts and error.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn set_job(
        &self,
        id: &str,
        state: &str,
        error: Option<&str>,
        frames_done: i64,
        localizations: i64,
    ) -> Result<(), ApiError> {
        self.with(|c| {
            c.execute(
                "UPDATE jobs SET state=?2, error=?3, frames_done=?4, localizations=?5 WHERE id=?1",
                params![id, state, error, frames_done, localizations],
            )
            .map(drop)
        })
    }

    /// Set a job's state only if it is currently `from`; true if changed.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn transition_job(&self, id: &str, from: &str, to: &str) -> Result<bool, ApiError> {
        self.with(|c| {
            Ok(c.execute(
                "UPDATE jobs SET state=?3 WHERE id=?1 AND state=?2",
                params![id, from, to],
            )? > 0)
        })
    }

    /// One job.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn job(&self, id: &str) -> Result<Option<JobRow>, ApiError> {
        self.with(|c| {
            c.query_row(
                "SELECT id, kind, calibration_id, state, error, frames_done, frames_total, localizations, params, \
                 created_unix_s FROM jobs WHERE id=?1",
                params![id],
                job_row,
            )
            .optional()
        })
    }

    /// All jobs, newest first.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn jobs(&self) -> Result<Vec<JobRow>, ApiError> {
        self.with(|c| {
            let mut st = c.prepare(
                "SELECT id, kind, calibration_id, state, error, frames_done, frames_total, localizations, params, \
                 created_unix_s FROM jobs ORDER BY created_unix_s DESC, id",
            )?;
            let rows = st.query_map([], job_row)?;
            rows.collect()
        })
    }

    /// Delete a job row; true if it existed.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn delete_job(&self, id: &str) -> Result<bool, ApiError> {
        self.with(|c| Ok(c.execute("DELETE FROM jobs WHERE id=?1", params![id])? > 0))
    }

    /// Number of jobs and calibrations per state: [(table, state, count)].
    ///
    /// # Errors
    /// SQLite errors.
    pub fn counts(&self) -> Result<Vec<(String, String, i64)>, ApiError> {
        self.with(|c| {
            let mut st = c.prepare(
                "SELECT 'job', state, COUNT(*) FROM jobs GROUP BY state \
                 UNION ALL SELECT 'calibration', state, COUNT(*) FROM calibrations GROUP BY state \
                 UNION ALL SELECT 'session', state, COUNT(*) FROM sessions GROUP BY state \
                 UNION ALL SELECT 'depthmap', state, COUNT(*) FROM depthmaps GROUP BY state",
            )?;
            let rows = st.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?;
            rows.collect()
        })
    }

    /// Number of queued jobs, calibrations and depth maps.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn queued(&self) -> Result<i64, ApiError> {
        self.with(|c| {
            c.query_row(
                "SELECT (SELECT COUNT(*) FROM jobs WHERE state='queued') + \
                 (SELECT COUNT(*) FROM calibrations WHERE state='queued') + \
                 (SELECT COUNT(*) FROM depthmaps WHERE state='queued')",
                [],
                |r| r.get(0),
            )
        })
    }

    /// Number of queued or running jobs and depth maps that use calibration `id`.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn calibration_users(&self, id: &str) -> Result<i64, ApiError> {
        self.with(|c| {
            c.query_row(
                "SELECT (SELECT COUNT(*) FROM jobs WHERE calibration_id=?1 AND state IN ('queued','running')) + \
                 (SELECT COUNT(*) FROM depthmaps WHERE calibration_id=?1 AND state IN ('queued','running'))",
                params![id],
                |r| r.get(0),
            )
        })
    }

    /// Insert an open session.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn insert_session(
        &self,
        id: &str,
        calibration_id: &str,
        params_json: &str,
    ) -> Result<(), ApiError> {
        self.insert(
            "sessions",
            &["id", "calibration_id", "state", "params"],
            params![id, calibration_id, state::OPEN, params_json],
        )
    }

    /// Update a session's counts, state and job.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn set_session(
        &self,
        id: &str,
        state: &str,
        frames: i64,
        localizations: i64,
        job_id: Option<&str>,
    ) -> Result<(), ApiError> {
        self.with(|c| {
            c.execute(
                "UPDATE sessions SET state=?2, frames=?3, localizations=?4, job_id=COALESCE(?5, job_id) \
                 WHERE id=?1",
                params![id, state, frames, localizations, job_id],
            )
            .map(drop)
        })
    }

    /// One session.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn session(&self, id: &str) -> Result<Option<SessionRow>, ApiError> {
        self.with(|c| {
            c.query_row(
                "SELECT id, calibration_id, state, frames, localizations, job_id, created_unix_s FROM sessions \
                 WHERE id=?1",
                params![id],
                |r| {
                    Ok(SessionRow {
                        id: r.get(0)?,
                        calibration_id: r.get(1)?,
                        state: r.get(2)?,
                        frames: r.get(3)?,
                        localizations: r.get(4)?,
                        job_id: r.get(5)?,
                        created_unix_s: r.get(6)?,
                    })
                },
            )
            .optional()
        })
    }
}

impl Db {
    /// Insert a queued depth map.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn insert_depthmap(
        &self,
        id: &str,
        calibration_id: &str,
        params_json: &str,
    ) -> Result<(), ApiError> {
        self.insert(
            "depthmaps",
            &["id", "calibration_id", "state", "params"],
            params![id, calibration_id, state::QUEUED, params_json],
        )
    }

    /// Set a depth map's state (and error, summary JSON).
    ///
    /// # Errors
    /// SQLite errors.
    pub fn set_depthmap(
        &self,
        id: &str,
        state: &str,
        error: Option<&str>,
        summary: Option<&str>,
    ) -> Result<(), ApiError> {
        self.set_outcome("depthmaps", id, state, error, summary)
    }

    /// Delete a depth-map row; true if it existed.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn delete_depthmap(&self, id: &str) -> Result<bool, ApiError> {
        self.with(|c| Ok(c.execute("DELETE FROM depthmaps WHERE id=?1", params![id])? > 0))
    }

    /// One depth map.
    ///
    /// # Errors
    /// SQLite errors.
    pub fn depthmap(&self, id: &str) -> Result<Option<DepthmapRow>, ApiError> {
        self.with(|c| {
            c.query_row(
                "SELECT id, calibration_id, state, error, params, summary, created_unix_s FROM depthmaps \
                 WHERE id=?1",
                params![id],
                |r| {
                    Ok(DepthmapRow {
                        id: r.get(0)?,
                        calibration_id: r.get(1)?,
                        state: r.get(2)?,
                        error: r.get(3)?,
                        params: json_or_null(r.get(4)?).unwrap_or(serde_json::Value::Null),
                        summary: json_or_null(r.get(5)?),
                        created_unix_s: r.get(6)?,
                    })
                },
            )
            .optional()
        })
    }
}

fn cal_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<CalibrationRow> {
    Ok(CalibrationRow {
        id: r.get(0)?,
        state: r.get(1)?,
        error: r.get(2)?,
        created_unix_s: r.get(3)?,
        source_name: r.get(4)?,
        summary: json_or_null(r.get(5)?),
    })
}

fn job_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<JobRow> {
    Ok(JobRow {
        id: r.get(0)?,
        kind: r.get(1)?,
        calibration_id: r.get(2)?,
        state: r.get(3)?,
        error: r.get(4)?,
        frames_done: r.get(5)?,
        frames_total: r.get(6)?,
        localizations: r.get(7)?,
        params: json_or_null(r.get(8)?).unwrap_or(serde_json::Value::Null),
        created_unix_s: r.get(9)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recover_marks_running_and_queued_interrupted_but_keeps_done() {
        let dir = tempfile::tempdir().unwrap();
        let db = Db::open(&dir.path().join("t.sqlite")).unwrap();
        db.insert_calibration("c1", None).unwrap();
        db.insert_calibration("c2", Some("s.tif")).unwrap();
        db.set_calibration("c2", state::DONE, None, Some("{\"a\":1}"))
            .unwrap();
        let job = |id, kind, state, frames_total, localizations| NewJob {
            id,
            kind,
            calibration_id: "c2",
            state,
            frames_total,
            localizations,
            params_json: "{}",
        };
        db.insert_job(&job("j1", "job", state::QUEUED, 10, 0))
            .unwrap();
        db.insert_job(&job("j2", "job", state::RUNNING, 10, 0))
            .unwrap();
        db.insert_job(&job("j3", "session", state::DONE, 4, 7))
            .unwrap();
        db.insert_depthmap("d1", "c2", "{}").unwrap();
        db.insert_depthmap("d2", "c2", "{}").unwrap();
        db.set_depthmap("d2", state::DONE, None, Some("{\"b\":2}"))
            .unwrap();
        assert_eq!(db.queued().unwrap(), 3);
        let (a, b, _) = db.recover().unwrap();
        assert_eq!((a, b), (1, 3));
        let d1 = db.depthmap("d1").unwrap().unwrap();
        assert_eq!(
            (d1.state.as_str(), d1.error.as_deref()),
            (state::FAILED, Some(INTERRUPTED))
        );
        let d2 = db.depthmap("d2").unwrap().unwrap();
        assert_eq!(d2.state, state::DONE);
        assert_eq!(d2.summary, Some(serde_json::json!({"b": 2})));
        for id in ["j1", "j2"] {
            let j = db.job(id).unwrap().unwrap();
            assert_eq!(j.state, state::FAILED);
            assert_eq!(j.error.as_deref(), Some(INTERRUPTED));
        }
        let j3 = db.job("j3").unwrap().unwrap();
        assert_eq!(
            (j3.state.as_str(), j3.frames_done, j3.localizations),
            ("done", 4, 7)
        );
        let c2 = db.calibration("c2").unwrap().unwrap();
        assert_eq!(c2.summary, Some(serde_json::json!({"a": 1})));
        assert_eq!(db.queued().unwrap(), 0);
        assert!(db.job("nope").unwrap().is_none());
    }
}
