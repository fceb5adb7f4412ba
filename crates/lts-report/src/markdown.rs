//! Markdown tables for the report.

/// A Markdown (GitHub-flavoured) table whose pipes line up in plain text.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct MarkdownTable {
    /// Column titles.
    pub headers: Vec<String>,
    /// Rows of cells; a row shorter than the header is padded with empty cells, a longer one adds
    /// columns with empty titles.
    pub rows: Vec<Vec<String>>,
}

impl MarkdownTable {
    /// A table with these column titles and no rows.
    pub fn new(headers: &[&str]) -> Self {
        Self {
            headers: headers.iter().map(|h| h.to_string()).collect(),
            rows: Vec::new(),
        }
    }

    /// Appends a row.
    pub fn push(&mut self, row: Vec<String>) {
        self.rows.push(row);
    }

    /// The table as Markdown: a header line, a `---` line and one line per row, each cell padded
    /// to its column's width (in characters, at least 3) so the pipes line up; `|` in a cell is
    /// escaped and line breaks become spaces. Every line ends with `\n`.
    pub fn to_markdown(&self) -> String {
        let ncols = self
            .rows
            .iter()
            .map(Vec::len)
            .chain(std::iter::once(self.headers.len()))
            .max()
            .unwrap_or(0);
        if ncols == 0 {
            return String::new();
        }
        let clean = |s: &str| {
            s.replace('|', "\\|")
                .replace("\r\n", " ")
                .replace('\n', " ")
        };
        let header: Vec<String> = (0..ncols)
            .map(|c| self.headers.get(c).map(|h| clean(h)).unwrap_or_default())
            .collect();
        let rows: Vec<Vec<String>> = self
            .rows
            .iter()
            .map(|r| {
                (0..ncols)
                    .map(|c| r.get(c).map(|s| clean(s)).unwrap_or_default())
                    .collect()
            })
            .collect();
        let mut widths = vec![3usize; ncols];
        for line in std::iter::once(&header).chain(rows.iter()) {
            for (w, cell) in widths.iter_mut().zip(line) {
                *w = (*w).max(cell.chars().count());
            }
        }
        let mut out = String::new();
        let mut line = |cells: &[String]| {
            out.push('|');
            for (cell, w) in cells.iter().zip(&widths) {
                out.push(' ');
                out.push_str(cell);
                out.extend(std::iter::repeat_n(' ', w - cell.chars().count()));
                out.push_str(" |");
            }
            out.push('\n');
        };
        line(&header);
        let dashes: Vec<String> = widths.iter().map(|w| "-".repeat(*w)).collect();
        line(&dashes);
        for r in &rows {
            line(r);
        }
        out
    }
}

/// `x` with 3 decimals (`0.957`), `n/a` for NaN; a value that rounds to zero is `0.000`, never
/// `-0.000`.
pub fn fmt3(x: f64) -> String {
    if x.is_nan() {
        return "n/a".to_string();
    }
    let s = format!("{x:.3}");
    if s == "-0.000" {
        "0.000".to_string()
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_table_is_exact() {
        let mut t = MarkdownTable::new(&["area", "ROC AUC", "n"]);
        t.push(vec!["area1".into(), fmt3(0.95678), "12".into()]);
        t.push(vec!["a|b".into(), fmt3(f64::NAN)]);
        let expected = "\
| area  | ROC AUC | n   |
| ----- | ------- | --- |
| area1 | 0.957   | 12  |
| a\\|b  | n/a     |     |
";
        assert_eq!(t.to_markdown(), expected);
    }

    #[test]
    fn long_rows_add_columns_and_empty_tables_are_empty() {
        let mut t = MarkdownTable::new(&["a"]);
        t.push(vec!["1".into(), "extra".into()]);
        assert_eq!(
            t.to_markdown(),
            "| a   |       |\n| --- | ----- |\n| 1   | extra |\n"
        );
        assert_eq!(MarkdownTable::new(&[]).to_markdown(), "");
    }

    #[test]
    fn fmt3_rounds_and_handles_nan() {
        assert_eq!(fmt3(0.9996), "1.000");
        assert_eq!(fmt3(0.12345), "0.123");
        assert_eq!(fmt3(-0.0001), "0.000");
        assert_eq!(fmt3(-1.5), "-1.500");
        assert_eq!(fmt3(f64::NAN), "n/a");
        assert_eq!(fmt3(f64::INFINITY), "inf");
    }
}
