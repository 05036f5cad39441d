//! The run's metrics file `metrics.jsonl`: one JSON object per metric record (a
//! [`messages::RecordLine`]: the record, tagged by kind, and when it arrived), written by the
//! launcher as records arrive and read back by a monitor that attaches late, so its window and
//! totals cover the whole run and not only what the bus still holds.

use messages::{Record, RecordLine};

/// One record as a JSON line; `unix_ms` is when it arrived (the rate of env steps is computed
/// from arrival times).
pub fn to_json(record: &Record, unix_ms: u64) -> String {
    serde_json::to_string(&RecordLine {
        unix_ms,
        record: record.clone(),
    })
    .expect("a record serialises")
}

/// A record of `to_json` back, with its arrival time (None for a line that is not one).
pub fn from_json(line: &str) -> Option<(Record, u64)> {
    serde_json::from_str::<RecordLine>(line)
        .ok()
        .map(|l| (l.record, l.unix_ms))
}
