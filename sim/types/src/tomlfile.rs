//! Reading TOML files into types: one helper for every `*.toml` h2r reads (tasks, suites, variants,
//! objects, strokes, materials, cameras, looks, the paper's figures), so every error names the file
//! and, for a parse error, the line.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

/// A TOML file that could not be read, parsed or validated; every case names the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TomlError {
    Read {
        path: PathBuf,
        message: String,
    },
    /// `message` is one line: `line N: …`.
    Parse {
        path: PathBuf,
        message: String,
    },
    Invalid {
        path: PathBuf,
        field: String,
        message: String,
    },
}

impl TomlError {
    #[must_use]
    pub fn path(&self) -> &Path {
        match self {
            Self::Read { path, .. } | Self::Parse { path, .. } | Self::Invalid { path, .. } => path,
        }
    }
}

impl std::fmt::Display for TomlError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Read { path, message } => write!(f, "cannot read {}: {message}", path.display()),
            Self::Parse { path, message } => write!(f, "{}: {message}", path.display()),
            Self::Invalid { path, field, message } => write!(f, "{}: field `{field}`: {message}", path.display()),
        }
    }
}

impl std::error::Error for TomlError {}

/// A TOML parse error as one line: `line N: message` (toml's own text spans several lines).
#[must_use]
pub fn toml_message(text: &str, e: &toml::de::Error) -> String {
    let msg = e.message().trim().replace('\n', " ");
    match e.span() {
        Some(span) => {
            let line = text[..span.start.min(text.len())].matches('\n').count() + 1;
            format!("line {line}: {msg}")
        }
        None => msg,
    }
}

/// Parses `text` (the contents of `path`) as a `T`.
pub fn parse<T: DeserializeOwned>(path: &Path, text: &str) -> Result<T, TomlError> {
    toml::from_str(text).map_err(|e| TomlError::Parse { path: path.into(), message: toml_message(text, &e) })
}

/// Reads and parses `path` as a `T`.
pub fn load<T: DeserializeOwned>(path: &Path) -> Result<T, TomlError> {
    let text =
        std::fs::read_to_string(path).map_err(|e| TomlError::Read { path: path.into(), message: e.to_string() })?;
    parse(path, &text)
}

/// Reads and parses `path` as a `T`, then checks it with `validate`, whose `(field, message)` is
/// reported with the file's name.
pub fn load_validated<T: DeserializeOwned>(
    path: &Path,
    validate: impl FnOnce(&T) -> Result<(), (String, String)>,
) -> Result<T, TomlError> {
    let value = load(path)?;
    validate(&value).map_err(|(field, message)| TomlError::Invalid { path: path.into(), field, message })?;
    Ok(value)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Thing {
        #[allow(dead_code)]
        size: f64,
    }

    #[test]
    fn errors_name_the_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("thing.toml");
        std::fs::write(&p, "\n\nsize = 1.0\ncolour = 3\n").unwrap();
        let e = load::<Thing>(&p).unwrap_err();
        assert_eq!(e.path(), p);
        assert!(matches!(&e, TomlError::Parse { message, .. } if message.starts_with("line 4: ")), "{e}");
        assert!(e.to_string().starts_with(&format!("{}: line 4: ", p.display())), "{e}");
        let e = load::<Thing>(&dir.path().join("missing.toml")).unwrap_err();
        assert!(e.to_string().starts_with("cannot read "), "{e}");
        std::fs::write(&p, "size = -1.0\n").unwrap();
        let e = load_validated::<Thing>(&p, |_| Err(("size".into(), "must be positive".into()))).unwrap_err();
        assert_eq!(e.to_string(), format!("{}: field `size`: must be positive", p.display()));
    }
}
