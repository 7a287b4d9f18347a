//! TensorBoard event files: every numeric field of every metrics row becomes a scalar, tag
//! `<kind>/<field>`, step = the row's `frame`. The format is TensorFlow's TFRecord (a length,
//! its masked CRC-32C, the bytes, their masked CRC-32C) of `tensorflow.Event` protos, encoded
//! here by hand: an Event holds `wall_time` (1, double), `step` (2, int64) and either
//! `file_version` (3, string) or `summary` (5), a Summary's `value`s (1) each a `tag` (1,
//! string) and a `simple_value` (2, float).
use serde_json::Value;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

/// The CRC-32C (Castagnoli) lookup table, reflected polynomial 0x82F63B78.
const CRC_TABLE: [u32; 256] = {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 {
                (c >> 1) ^ 0x82F6_3B78
            } else {
                c >> 1
            };
            k += 1;
        }
        table[i] = c;
        i += 1;
    }
    table
};

/// CRC-32C of `data` (the checksum TFRecord uses).
pub fn crc32c(data: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in data {
        c = CRC_TABLE[((c ^ b as u32) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

/// TFRecord's masked CRC: rotate right by 15 and add a constant.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    crc32c(data).rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One TFRecord around `data`.
pub fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc32c(data).to_le_bytes());
    out
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn len_field(out: &mut Vec<u8>, field: u32, bytes: &[u8]) {
    varint(out, ((field << 3) | 2) as u64);
    varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

fn event_header(wall_time: f64, step: i64) -> Vec<u8> {
    let mut e = vec![0x09]; // field 1, fixed64
    e.extend_from_slice(&wall_time.to_le_bytes());
    if step != 0 {
        e.push(0x10); // field 2, varint
        varint(&mut e, step as u64);
    }
    e
}

/// An Event carrying `file_version` (the first record of every event file).
pub fn file_version_event(wall_time: f64, version: &str) -> Vec<u8> {
    let mut e = event_header(wall_time, 0);
    len_field(&mut e, 3, version.as_bytes());
    e
}

/// An Event carrying a Summary of scalar values.
pub fn scalars_event(wall_time: f64, step: i64, values: &[(String, f32)]) -> Vec<u8> {
    let mut summary = Vec::new();
    for (tag, v) in values {
        let mut value = Vec::new();
        len_field(&mut value, 1, tag.as_bytes());
        value.push(0x15); // field 2, fixed32
        value.extend_from_slice(&v.to_le_bytes());
        len_field(&mut summary, 1, &value);
    }
    let mut e = event_header(wall_time, step);
    len_field(&mut e, 5, &summary);
    e
}

/// The scalars of one metrics row: (step, [(tag, value)]), or None for a row without `kind`
/// or `frame`. Numbers and booleans (as 0/1) count; strings, nulls, arrays and objects do not.
pub fn row_scalars(row: &Value) -> Option<(i64, Vec<(String, f32)>)> {
    let obj = row.as_object()?;
    let kind = obj.get("kind")?.as_str()?;
    let step = obj.get("frame")?.as_i64()?;
    let mut values = Vec::new();
    for (k, v) in obj {
        let x = match v {
            Value::Number(n) => n.as_f64(),
            Value::Bool(b) => Some(if *b { 1.0 } else { 0.0 }),
            _ => None,
        };
        if let Some(x) = x.filter(|x| x.is_finite()) {
            values.push((format!("{kind}/{k}"), x as f32));
        }
    }
    Some((step, values))
}

/// The prefix of the event files this program writes (TensorBoard reads any file whose name
/// contains `tfevents`; the `cp3er` part tells ours apart from anybody else's).
pub const FILE_PREFIX: &str = "events.out.tfevents.";
const FILE_MARK: &str = ".cp3er.";

/// Whether `name` is an event file written by [`EventWriter`].
pub fn is_ours(name: &str) -> bool {
    name.starts_with(FILE_PREFIX) && name.contains(FILE_MARK)
}

fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// An event file being written. Writes go through a buffer that `flush` empties; a crash can
/// lose the rows since the last flush or leave a torn last record, which TensorBoard's reader
/// stops at (and which the next `RunDir::open` rewrites from metrics.jsonl).
pub struct EventWriter {
    file: BufWriter<std::fs::File>,
    pub path: PathBuf,
}

impl EventWriter {
    /// Creates a new event file in `dir` and writes its `file_version` record.
    pub fn create(dir: &Path) -> io::Result<Self> {
        let now = unix_now();
        let mut n = 0;
        let path = loop {
            let p = dir.join(format!(
                "{FILE_PREFIX}{:010}{FILE_MARK}{}.{n}",
                now as u64,
                std::process::id()
            ));
            if !p.exists() {
                break p;
            }
            n += 1;
        };
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)?;
        let mut w = EventWriter {
            file: BufWriter::new(file),
            path,
        };
        w.file
            .write_all(&record(&file_version_event(now, "brain.Event:2")))?;
        Ok(w)
    }

    /// Appends the scalars of `row` (nothing for a row without kind or frame), stamped
    /// `wall_time` (seconds since the Unix epoch).
    pub fn write_row(&mut self, row: &Value, wall_time: f64) -> io::Result<()> {
        if let Some((step, values)) = row_scalars(row) {
            if !values.is_empty() {
                self.file
                    .write_all(&record(&scalars_event(wall_time, step, &values)))?;
            }
        }
        Ok(())
    }

    /// Appends `row`, stamped now.
    pub fn write_row_now(&mut self, row: &Value) -> io::Result<()> {
        self.write_row(row, unix_now())
    }

    pub fn flush(&mut self) -> io::Result<()> {
        self.file.flush()
    }
}

/// Replaces the event files of `dir` written by this program with one holding every row of
/// `rows` (the run's metrics.jsonl), so TensorBoard shows what metrics.jsonl has, also after a
/// resume dropped the rows past its checkpoint. Row `i` is stamped `anchor - (last wall_time -
/// its wall_time)` (`anchor`: when the last row was written, e.g. metrics.jsonl's mtime).
pub fn rewrite(dir: &Path, rows: &[Value], anchor: f64) -> io::Result<EventWriter> {
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        if entry.file_name().to_str().is_some_and(is_ours) {
            std::fs::remove_file(entry.path())?;
        }
    }
    let mut w = EventWriter::create(dir)?;
    let wall = |r: &Value| r.get("wall_time").and_then(Value::as_f64);
    let last = rows.iter().rev().find_map(wall).unwrap_or(0.0);
    for r in rows {
        let t = wall(r).map(|t| anchor - (last - t)).unwrap_or(anchor);
        w.write_row(r, t)?;
    }
    w.flush()?;
    Ok(w)
}

#[cfg(test)]
/// Reads the scalars of an event file back (for tests and checks): (tag, step, value) per value,
/// verifying every record's CRCs.
pub fn read_scalars(path: &Path) -> io::Result<Vec<(String, i64, f32)>> {
    let bytes = std::fs::read(path)?;
    let bad = |m: &str| {
        io::Error::new(
            io::ErrorKind::InvalidData,
            format!("{}: {m}", path.display()),
        )
    };
    let mut out = Vec::new();
    let mut at = 0;
    while at < bytes.len() {
        if bytes.len() - at < 12 {
            return Err(bad("torn record header"));
        }
        let len_bytes = &bytes[at..at + 8];
        let len = u64::from_le_bytes(len_bytes.try_into().map_err(|_| bad("length"))?) as usize;
        let crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().map_err(|_| bad("crc"))?);
        if crc != masked_crc32c(len_bytes) {
            return Err(bad("length CRC mismatch"));
        }
        let data = bytes
            .get(at + 12..at + 12 + len)
            .ok_or_else(|| bad("torn record"))?;
        let crc = bytes
            .get(at + 12 + len..at + 16 + len)
            .ok_or_else(|| bad("torn record"))?;
        if u32::from_le_bytes(crc.try_into().map_err(|_| bad("crc"))?) != masked_crc32c(data) {
            return Err(bad("data CRC mismatch"));
        }
        decode_event(data, &mut out).ok_or_else(|| bad("not an Event this reader knows"))?;
        at += 16 + len;
    }
    Ok(out)
}

#[cfg(test)]
fn read_varint(b: &[u8], at: &mut usize) -> Option<u64> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let x = *b.get(*at)?;
        *at += 1;
        v |= ((x & 0x7f) as u64) << shift;
        if x & 0x80 == 0 {
            return Some(v);
        }
    }
    None
}

#[cfg(test)]
/// Splits a message into (field, wire type, payload) triples (varints as their 8 LE bytes).
fn fields(b: &[u8]) -> Option<Vec<(u32, u8, Vec<u8>)>> {
    let mut out = Vec::new();
    let mut at = 0;
    while at < b.len() {
        let key = read_varint(b, &mut at)?;
        let (field, wire) = ((key >> 3) as u32, (key & 7) as u8);
        let payload = match wire {
            0 => read_varint(b, &mut at)?.to_le_bytes().to_vec(),
            1 => {
                at += 8;
                b.get(at - 8..at)?.to_vec()
            }
            2 => {
                let n = read_varint(b, &mut at)? as usize;
                at += n;
                b.get(at - n..at)?.to_vec()
            }
            5 => {
                at += 4;
                b.get(at - 4..at)?.to_vec()
            }
            _ => return None,
        };
        out.push((field, wire, payload));
    }
    Some(out)
}

#[cfg(test)]
fn decode_event(b: &[u8], out: &mut Vec<(String, i64, f32)>) -> Option<()> {
    let fs = fields(b)?;
    let step = fs
        .iter()
        .find(|f| f.0 == 2 && f.1 == 0)
        .map(|f| i64::from_le_bytes(f.2[..8].try_into().unwrap_or_default()))
        .unwrap_or(0);
    for (_, _, summary) in fs.iter().filter(|f| f.0 == 5 && f.1 == 2) {
        for (_, _, value) in fields(summary)?.iter().filter(|f| f.0 == 1 && f.1 == 2) {
            let vf = fields(value)?;
            let tag = vf.iter().find(|f| f.0 == 1 && f.1 == 2)?;
            let v = vf.iter().find(|f| f.0 == 2 && f.1 == 5)?;
            out.push((
                String::from_utf8(tag.2.clone()).ok()?,
                step,
                f32::from_le_bytes(v.2[..4].try_into().ok()?),
            ));
        }
    }
    Some(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn crc32c_matches_known_values() {
        // The check value of CRC-32C, and RFC 3720's (iSCSI) test vectors B.4.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
        assert_eq!(crc32c(&[0xffu8; 32]), 0x62A8_AB43);
        let inc: Vec<u8> = (0u8..32).collect();
        assert_eq!(crc32c(&inc), 0x46DD_794E);
        assert_eq!(crc32c(b""), 0);
        // The mask: rotate right by 15, add 0xa282ead8 (0xE3069283 -> 0xC78AB0E5).
        assert_eq!(masked_crc32c(b"123456789"), 0xC78A_B0E5);
    }

    #[test]
    fn records_frame_data_with_checked_lengths() {
        let r = record(b"abc");
        assert_eq!(r.len(), 3 + 16);
        assert_eq!(&r[..8], &3u64.to_le_bytes());
        assert_eq!(&r[12..15], b"abc");
        assert_eq!(
            u32::from_le_bytes(r[15..19].try_into().unwrap()),
            masked_crc32c(b"abc")
        );
    }

    #[test]
    fn rows_become_tagged_scalars_and_read_back() {
        let dir = std::env::temp_dir().join(format!("cp3er-tb-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let rows = [
            json!({"kind": "train", "frame": 1000, "wall_time": 1.5, "episode_return": -3.25,
                   "success": true, "note": "x", "success_rate": null}),
            json!({"kind": "eval", "frame": 2000, "wall_time": 3.0, "episode_return": 7.0}),
            json!({"no_kind": 1}),
        ];
        let mut w = rewrite(&dir, &rows[..1], 1e9).unwrap();
        w.write_row_now(&rows[1]).unwrap();
        w.write_row_now(&rows[2]).unwrap();
        w.flush().unwrap();
        let got = read_scalars(&w.path).unwrap();
        let find = |tag: &str, step: i64| {
            got.iter()
                .find(|(t, s, _)| t == tag && *s == step)
                .map(|x| x.2)
        };
        assert_eq!(find("train/episode_return", 1000), Some(-3.25));
        assert_eq!(find("train/frame", 1000), Some(1000.0));
        assert_eq!(find("train/wall_time", 1000), Some(1.5));
        assert_eq!(find("train/success", 1000), Some(1.0));
        assert_eq!(find("eval/episode_return", 2000), Some(7.0));
        assert!(find("train/note", 1000).is_none() && find("train/success_rate", 1000).is_none());
        assert_eq!(got.len(), 4 + 3, "{got:?}");
        // A rewrite replaces our files (and only ours).
        std::fs::write(dir.join("events.out.tfevents.1.other"), b"").unwrap();
        let w2 = rewrite(&dir, &rows[1..2], 1e9).unwrap();
        let names: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names.iter().filter(|n| is_ours(n)).count(), 1, "{names:?}");
        assert!(names.iter().any(|n| n == "events.out.tfevents.1.other"));
        assert_eq!(read_scalars(&w2.path).unwrap().len(), 3);
        // A torn last record is detected.
        let mut bytes = std::fs::read(&w2.path).unwrap();
        bytes.truncate(bytes.len() - 2);
        std::fs::write(&w2.path, &bytes).unwrap();
        assert!(read_scalars(&w2.path).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
