//! `run.mcap`: the recording as an MCAP file (zstd-compressed chunks, with message, chunk and
//! summary indexes so Foxglove can seek), written by the `mcap` crate.
//!
//! The file is written as `run.mcap.tmp` and renamed when the run finishes, like every other
//! file of a run; a failed run leaves no `run.mcap` behind.

use super::channels::Channels;
use crate::output::{io_err, RecordError};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// The file name.
pub const FILE: &str = "run.mcap";

/// An open MCAP file.
pub struct McapSink {
    w: Option<::mcap::Writer<BufWriter<File>>>,
    ids: Vec<u16>,
    seq: Vec<u32>,
    tmp: PathBuf,
    path: PathBuf,
    /// Messages written.
    pub messages: u64,
}

fn mcap_err(path: &Path) -> impl FnOnce(::mcap::McapError) -> RecordError + '_ {
    move |e| RecordError { path: path.display().to_string(), source: std::io::Error::other(e.to_string()) }
}

impl McapSink {
    /// Creates `dir/run.mcap.tmp` with every channel of `channels` and a `run` metadata record.
    pub fn create(dir: &Path, channels: &Channels, metadata: BTreeMap<String, String>) -> Result<Self, RecordError> {
        let path = dir.join(FILE);
        let tmp = dir.join(format!("{FILE}.tmp"));
        if path.exists() {
            std::fs::remove_file(&path).map_err(io_err(&path))?;
        }
        let file = File::create(&tmp).map_err(io_err(&tmp))?;
        let mut w = ::mcap::WriteOptions::new()
            .compression(Some(::mcap::Compression::Zstd))
            .profile("")
            .library(concat!("mlcd ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(mcap_err(&tmp))?;
        let mut schemas: BTreeMap<&str, u16> = BTreeMap::new();
        let mut ids = Vec::with_capacity(channels.list().len());
        for c in channels.list() {
            let sid = match schemas.get(c.schema_name) {
                Some(&id) => id,
                None => {
                    let id = w.add_schema(c.schema_name, "jsonschema", c.schema.as_bytes()).map_err(mcap_err(&tmp))?;
                    schemas.insert(c.schema_name, id);
                    id
                }
            };
            ids.push(w.add_channel(sid, &c.topic, "json", &BTreeMap::new()).map_err(mcap_err(&tmp))?);
        }
        w.write_metadata(&::mcap::records::Metadata { name: "run".into(), metadata }).map_err(mcap_err(&tmp))?;
        let n = ids.len();
        Ok(Self { w: Some(w), ids, seq: vec![0; n], tmp, path, messages: 0 })
    }

    /// Writes one message on channel index `ch` (of [`Channels::list`]) at `log_ns`.
    pub fn write(&mut self, ch: usize, log_ns: u64, data: &[u8]) -> Result<(), RecordError> {
        let (Some(w), Some(&id)) = (self.w.as_mut(), self.ids.get(ch)) else {
            return Err(RecordError {
                path: self.tmp.display().to_string(),
                source: std::io::Error::other(format!("no channel {ch} or the file was already completed")),
            });
        };
        self.seq[ch] += 1;
        let header = ::mcap::records::MessageHeader {
            channel_id: id,
            sequence: self.seq[ch],
            log_time: log_ns,
            publish_time: log_ns,
        };
        w.write_to_known_channel(&header, data).map_err(mcap_err(&self.tmp))?;
        self.messages += 1;
        Ok(())
    }

    /// Writes the summary and footer, syncs, and renames into place. Returns the file's size.
    pub fn finish(mut self) -> Result<u64, RecordError> {
        if let Some(mut w) = self.w.take() {
            w.finish().map_err(mcap_err(&self.tmp))?;
            let buf = w.into_inner();
            let f = buf
                .into_inner()
                .map_err(|e| RecordError { path: self.tmp.display().to_string(), source: e.into_error() })?;
            f.sync_all().map_err(io_err(&self.tmp))?;
        }
        std::fs::rename(&self.tmp, &self.path).map_err(io_err(&self.path))?;
        std::fs::metadata(&self.path).map(|m| m.len()).map_err(io_err(&self.path))
    }
}

impl Drop for McapSink {
    fn drop(&mut self) {
        drop(self.w.take());
        if self.tmp.exists() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}
