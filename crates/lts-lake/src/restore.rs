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

    /// Restores damaged labels files of a site from its labels computed again (`ids` and
    /// `maps` as [`Lake::write_labels`] takes them); returns the paths restored.
    pub fn restore_labels(
        &self,
        site: &SiteId,
        ids: &[SessionId],
        maps: &[LabelMap],
        targets: &[String],
    ) -> Result<Vec<String>> {
        let batches = ids
            .iter()
            .zip(maps)
            .map(|(s, m)| crate::derived::labels_batch(site, s, m, ids))
            .collect::<Result<Vec<_>>>()?;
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
