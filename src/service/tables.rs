//! Localisation tables in responses: one writer for every format (`io::table::TableWriter`), a finished job's result
//! file converted and filtered by frame while it streams ([`write_table`]), and response bodies produced
//! on a blocking thread in 64 KiB chunks ([`stream_body`]).

use std::io::{self, BufRead, BufReader, Write};
use std::path::Path;

use axum::body::Body;
use bytes::Bytes;
use serde_json::Value;
use tokio::sync::mpsc;

use crate::io::table::{TableFormat, TableWriter};

/// Chunk size of streamed bodies (bytes).
const CHUNK: usize = 64 * 1024;

/// A `Write` that sends 64 KiB chunks into a response body channel (blocking; use on a blocking thread).
pub(crate) struct ChannelWriter {
    buf: Vec<u8>,
    tx: mpsc::Sender<Result<Bytes, io::Error>>,
}

impl ChannelWriter {
    fn send(&mut self) -> io::Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let b = Bytes::from(std::mem::replace(&mut self.buf, Vec::with_capacity(CHUNK)));
        self.tx
            .blocking_send(Ok(b))
            .map_err(|_| io::Error::new(io::ErrorKind::BrokenPipe, "client went away"))
    }
}

impl Write for ChannelWriter {
    fn write(&mut self, data: &[u8]) -> io::Result<usize> {
        self.buf.extend_from_slice(data);
        if self.buf.len() >= CHUNK {
            self.send()?;
        }
        Ok(data.len())
    }
    fn flush(&mut self) -> io::Result<()> {
        self.send()
    }
}

/// A response body produced by `produce` on a blocking thread, streamed in chunks.
pub(crate) fn stream_body<F>(produce: F) -> Body
where
    F: FnOnce(&mut ChannelWriter) -> io::Result<()> + Send + 'static,
{
    let (tx, rx) = mpsc::channel::<Result<Bytes, io::Error>>(4);
    tokio::task::spawn_blocking(move || {
        let mut w = ChannelWriter {
            buf: Vec::with_capacity(CHUNK),
            tx: tx.clone(),
        };
        let r = produce(&mut w).and_then(|_| w.flush());
        if let Err(e) = r {
            if e.kind() != io::ErrorKind::BrokenPipe {
                tracing::error!(error = %e, "streaming a table failed");
                let _ = tx.blocking_send(Err(e));
            }
        }
    });
    let stream = futures_util::stream::unfold(rx, |mut rx| async move {
        rx.recv().await.map(|item| (item, rx))
    });
    Body::from_stream(stream)
}

/// Copy the result table at `csv` (ThunderSTORM CSV as written by the job) to `out` in `format`, keeping
/// only rows whose 0-based frame is in `frames` = [first, end). Row ids are the rows' ids in the full table.
/// Memory is bounded by a chunk of rows.
pub(crate) fn write_table(
    csv: &Path,
    metadata: &Value,
    format: TableFormat,
    frames: Option<(u32, u32)>,
    out: &mut dyn Write,
) -> io::Result<()> {
    let file = std::fs::File::open(csv)?;
    if format == TableFormat::Csv && frames.is_none() {
        let mut r = BufReader::with_capacity(CHUNK, file);
        io::copy(&mut r, out)?;
        return Ok(());
    }
    let mut r = BufReader::with_capacity(CHUNK, file);
    let mut header = String::new();
    r.read_line(&mut header)?;
    let mut w = TableWriter::new(out, format)?;
    let (lo, hi) = frames.unwrap_or((0, u32::MAX));
    let mut id = 0u64;
    let mut chunk = String::with_capacity(CHUNK * 2);
    let mut line = String::new();
    let mut eof = false;
    while !eof {
        chunk.clear();
        chunk.push_str(&header);
        let mut lines = 0;
        while lines < 2048 {
            line.clear();
            if r.read_line(&mut line)? == 0 {
                eof = true;
                break;
            }
            if line.trim().is_empty() {
                continue;
            }
            chunk.push_str(&line);
            lines += 1;
        }
        if lines == 0 {
            break;
        }
        let t = crate::io::table::read_csv(chunk.as_bytes())
            .map_err(|e| io::Error::new(io::ErrorKind::InvalidData, e.to_string()))?;
        for loc in &t.rows {
            id += 1;
            if loc.frame < lo || loc.frame >= hi {
                continue;
            }
            w.write_row(loc, id)?;
        }
    }
    w.finish(metadata).map(drop)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::table::LocTable;
    use crate::io::table::Localization;
    use serde_json::json;

    fn table(n: usize) -> LocTable {
        LocTable::new(
            (0..n)
                .map(|i| {
                    let mut l = Localization::new(
                        (i / 3) as u32,
                        100.0 + i as f64 * 0.1,
                        7.25,
                        -3.5 * i as f64,
                    );
                    l.status = (i % 2) as u8;
                    l
                })
                .collect(),
        )
    }

    #[test]
    fn filtered_and_converted_tables_match_the_in_memory_writers() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.csv");
        // More rows than one parse chunk, so chunk boundaries are exercised.
        let t = table(5000);
        crate::io::table::write_path(&t, &p, TableFormat::Csv).unwrap();
        let meta = json!({"k": 1});
        // Unfiltered CSV is the file itself.
        let mut out = Vec::new();
        write_table(&p, &meta, TableFormat::Csv, None, &mut out).unwrap();
        assert_eq!(out, std::fs::read(&p).unwrap());
        // JSON equals the library's writer on the same table.
        let mut out = Vec::new();
        write_table(&p, &meta, TableFormat::Json, None, &mut out).unwrap();
        let mut want = Vec::new();
        crate::io::table::write(
            &LocTable {
                rows: t.rows.clone(),
                metadata: meta.clone(),
            },
            &mut want,
            TableFormat::Json,
        )
        .unwrap();
        assert_eq!(
            String::from_utf8(out).unwrap(),
            String::from_utf8(want).unwrap()
        );
        // Frame filter [10, 20): rows 30..60, ids kept.
        let mut out = Vec::new();
        write_table(&p, &meta, TableFormat::Ndjson, Some((10, 20)), &mut out).unwrap();
        let lines: Vec<serde_json::Value> = String::from_utf8(out)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(lines.len(), 30);
        assert_eq!(lines[0]["id"], 31);
        assert_eq!(lines[0]["frame"], 10);
        assert_eq!(lines[29]["frame"], 19);
        assert_eq!(lines[29]["id"], 60);
    }
}
