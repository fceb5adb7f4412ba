//! Putting damaged data files back from a rebuild of their rows.
//!
//! A stage run again on the same inputs writes the same rows, and [`crate::writer`] encodes them
//! to the same bytes; when a rebuilt file hashes as a damaged file's name records, it is written
//! back at that file's path. The log, every table version and time travel are then as they
//! were, and no commit is needed. A rebuild that comes out different restores nothing (the
//! caller says so), so a repair never replaces data by something else.

use lts_core::{LabelMap, ModelId, PredictionMap, PreparedMap, SessionId, SiteId};

use crate::error::Result;
use crate::lake::Lake;
use crate::poses::PoseRow;
use crate::schema::{LABELS, POSES, PREDICTIONS, PREPARED, TableSpec};
use crate::writer::DataWriter;

impl Lake {
    /// Restores the files of `targets` (paths inside table `spec`) that `batches` reproduce
    /// bit for bit; returns the paths restored.
    pub(crate) fn restore_batches(
        &self,
        spec: &TableSpec,
        batches: &[arrow::array::RecordBatch],
        targets: &[String],
    ) -> Result<Vec<String>> {
        self.block_on(async {
            let table = self.load(spec, None).await?;
            let w = DataWriter::for_table(spec, &table);
            let mut restored = Vec::new();
            for b in batches {
                restored.extend(w.restore(b, targets).await?);
            }
            Ok(restored)
        })
    }

    /// Restores damaged prepared files (`targets`, paths in the prepared table) of a session
    /// from its prepared points computed again; returns the paths restored.
    pub fn restore_prepared(
        &self,
        site: &SiteId,
        session: &SessionId,
        map: &PreparedMap,
        targets: &[String],
    ) -> Result<Vec<String>> {
        let b = crate::derived::prepared_batch(site, session, map)?;
        self.restore_batches(&PREPARED, &[b], targets)
    }

    /// Restores damaged files of a site's map from the map fused again; returns the paths
    /// restored.
    pub fn restore_map(
        &self,
        site: &SiteId,
        map: &lts_core::LongTermMap,
        targets: &[String],
    ) -> Result<Vec<String>> {
        let b = crate::maps::map_batch(site, map)?;
        self.restore_batches(&crate::schema::MAPS, &[b], targets)
    }

    /// Restores damaged labels files of a site from its labels computed again (`ids` and
    /// `maps` as [`Lake::write_labels`] takes them); returns the paths restored.
    pub fn restore_labels(
        &self,
        site: &SiteId,
        ids: &[SessionId],
        maps: &[LabelMap],
        targets: &[String],
    ) -> Result<Vec<String>> {
        // A session's files as they are written now, and, for a session of more points than
        // one file holds, its one file as lts wrote labels before they were cut into files.
        let mut batches = Vec::new();
        for (s, m) in ids.iter().zip(maps) {
            batches.extend(crate::derived::labels_files(site, s, m, ids)?);
            if m.len() > crate::derived::LABELS_FILE_ROWS {
                batches.push(crate::derived::labels_batch(site, s, m, ids)?);
            }
        }
        self.restore_batches(&LABELS, &batches, targets)
    }

    /// Restores a damaged poses file of a session from its poses read again from the sources;
    /// returns the paths restored.
    pub fn restore_poses(
        &self,
        site: &SiteId,
        session: &SessionId,
        rows: &[PoseRow],
        targets: &[String],
    ) -> Result<Vec<String>> {
        if rows.is_empty() {
            return Ok(Vec::new());
        }
        let b = crate::poses::batch(site, session, rows)?;
        self.restore_batches(&POSES, &[b], targets)
    }

    /// Restores a damaged predictions file of a session from the model's scores computed
    /// again; returns the paths restored.
    pub fn restore_predictions(
        &self,
        site: &SiteId,
        session: &SessionId,
        model: &ModelId,
        map: &PredictionMap,
        targets: &[String],
    ) -> Result<Vec<String>> {
        let b = crate::predictions::predictions_batch(site, session, model, map)?;
        self.restore_batches(&PREDICTIONS, &[b], targets)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::writer::Encoding;

    /// A file written before the float columns were encoded plain, or before zstd at level 1, is
    /// rebuilt in the encoding it was written with.
    #[test]
    fn a_file_of_an_older_encoding_is_restored_in_it() {
        let dir = tempfile::tempdir().expect("tmp");
        let lake = Lake::open(dir.path().to_str().expect("utf-8")).expect("lake");
        let (site, session) = (SiteId::new("s").unwrap(), SessionId::new("a").unwrap());
        let n = 5000;
        let map = PreparedMap {
            xyz: (0..n)
                .map(|i| [i as f32 * 0.013, (i % 97) as f32 * 0.7, (i % 13) as f32])
                .collect(),
            ground: (0..n).map(|i| i % 5 == 0).collect(),
            outlier: (0..n).map(|i| i % 41 == 0).collect(),
            normal: (0..n).map(|_| [0.0, 0.0, 1.0]).collect(),
        };
        lake.write_prepared(&site, &session, &map).expect("write");
        let batch = crate::derived::prepared_batch(&site, &session, &map).expect("batch");
        let encode = |encoding| {
            lake.block_on(async {
                let table = lake.load(&PREPARED, None).await.expect("table");
                let w = DataWriter::for_table(&PREPARED, &table);
                let (_, part) = w.split(&batch).expect("split").remove(0);
                w.encode(&part, encoding).expect("encode")
            })
        };
        let current = encode(Encoding::CURRENT);
        let defaults = encode(Encoding::Defaults);
        assert!(
            current.0.len() < defaults.0.len(),
            "plain floats are smaller here"
        );
        for older in [Encoding::PlainFloats, Encoding::Defaults] {
            let legacy = encode(older);
            assert_ne!(legacy.1, current.1, "{older:?} gives the same bytes");
            let target = format!(
                "site=s/session=a/{}",
                crate::checksum::file_name("0000", &legacy.1)
            );
            let restored = lake
                .restore_prepared(&site, &session, &map, std::slice::from_ref(&target))
                .expect("restore");
            assert_eq!(restored, vec![target.clone()]);
            let on_disk = std::fs::read(dir.path().join("prepared").join(&target)).expect("file");
            assert_eq!(crate::hash::sha256(&on_disk), legacy.1);
        }
    }
}
