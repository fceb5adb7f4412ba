//! Writing a query's result: an aligned table, CSV, JSON (an array of objects) or Parquet.

use std::io::Write;

use arrow::array::RecordBatch;
use arrow::datatypes::SchemaRef;

use crate::SqlError;

/// How a result is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputFormat {
    /// An aligned text table, for people.
    Table,
    /// CSV with a header row.
    Csv,
    /// A JSON array of objects, one per row.
    Json,
    /// A Parquet file (zstd).
    Parquet,
}

impl std::str::FromStr for OutputFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "table" => Ok(Self::Table),
            "csv" => Ok(Self::Csv),
            "json" => Ok(Self::Json),
            "parquet" => Ok(Self::Parquet),
            other => Err(format!("{other}: want table, csv, json or parquet")),
        }
    }
}

fn out_err(e: impl std::fmt::Display) -> SqlError {
    SqlError::Output(e.to_string())
}

/// Writes `batches` (of `schema`) to `out` as `format`.
pub fn write_batches(
    schema: &SchemaRef,
    batches: &[RecordBatch],
    format: OutputFormat,
    out: &mut dyn Write,
) -> Result<(), SqlError> {
    match format {
        OutputFormat::Table => {
            let t = arrow::util::pretty::pretty_format_batches_with_schema(schema.clone(), batches)
                .map_err(out_err)?;
            writeln!(out, "{t}").map_err(out_err)?;
        }
        OutputFormat::Csv => {
            let mut w = arrow::csv::WriterBuilder::new()
                .with_header(true)
                .build(&mut *out);
            if batches.is_empty() {
                w.write(&RecordBatch::new_empty(schema.clone()))
                    .map_err(out_err)?;
            }
            for b in batches {
                w.write(b).map_err(out_err)?;
            }
        }
        OutputFormat::Json => {
            let mut w = arrow::json::ArrayWriter::new(&mut *out);
            for b in batches {
                w.write(b).map_err(out_err)?;
            }
            // No rows give `[]`, still JSON.
            w.finish().map_err(out_err)?;
            writeln!(out).map_err(out_err)?;
        }
        OutputFormat::Parquet => {
            let props = parquet::file::properties::WriterProperties::builder()
                .set_compression(parquet::basic::Compression::ZSTD(Default::default()))
                .build();
            let mut buf = Vec::new();
            let mut w = parquet::arrow::ArrowWriter::try_new(&mut buf, schema.clone(), Some(props))
                .map_err(out_err)?;
            for b in batches {
                w.write(b).map_err(out_err)?;
            }
            w.close().map_err(out_err)?;
            out.write_all(&buf).map_err(out_err)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{Float64Array, StringArray};
    use arrow::datatypes::{DataType, Field, Schema};
    use std::sync::Arc;

    fn sample() -> (SchemaRef, Vec<RecordBatch>) {
        let schema = Arc::new(Schema::new(vec![
            Field::new("session", DataType::Utf8, false),
            Field::new("mean", DataType::Float64, false),
        ]));
        let b = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(StringArray::from(vec!["s00", "s01"])),
                Arc::new(Float64Array::from(vec![0.25, 0.5])),
            ],
        )
        .unwrap();
        (schema, vec![b])
    }

    fn text(format: OutputFormat, empty: bool) -> String {
        let (schema, batches) = sample();
        let batches = if empty { Vec::new() } else { batches };
        let mut out = Vec::new();
        write_batches(&schema, &batches, format, &mut out).unwrap();
        String::from_utf8(out).unwrap()
    }

    #[test]
    fn csv_json_and_table() {
        assert_eq!(
            text(OutputFormat::Csv, false),
            "session,mean\ns00,0.25\ns01,0.5\n"
        );
        assert_eq!(
            text(OutputFormat::Json, false),
            "[{\"session\":\"s00\",\"mean\":0.25},{\"session\":\"s01\",\"mean\":0.5}]\n"
        );
        let t = text(OutputFormat::Table, false);
        assert!(
            t.contains("| session | mean |") && t.contains("| s01     | 0.5  |"),
            "{t}"
        );
        // No rows: still a header, an empty array.
        assert_eq!(text(OutputFormat::Csv, true), "session,mean\n");
        assert_eq!(text(OutputFormat::Json, true), "[]\n");
    }

    #[test]
    fn parquet_reads_back() {
        let (schema, batches) = sample();
        let mut out = Vec::new();
        write_batches(&schema, &batches, OutputFormat::Parquet, &mut out).unwrap();
        let r = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
            bytes::Bytes::from(out),
        )
        .unwrap()
        .build()
        .unwrap();
        let got: Vec<RecordBatch> = r.collect::<Result<_, _>>().unwrap();
        assert_eq!(got, batches);
    }
}
