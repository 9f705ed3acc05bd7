//! Shared parsing and validation of env config tables (the `[env]` section of a topology).

use serde::de::DeserializeOwned;

use crate::EnvError;

pub(crate) fn config_error(
    field: &str,
    value: impl std::fmt::Display,
    expected: impl Into<String>,
) -> EnvError {
    EnvError::Config {
        field: field.to_string(),
        value: value.to_string(),
        expected: expected.into(),
    }
}

pub(crate) fn positive(field: &str, value: f64) -> Result<(), EnvError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(config_error(field, value, "a finite number > 0"))
    }
}

pub(crate) fn non_negative(field: &str, value: f64) -> Result<(), EnvError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(config_error(field, value, "a finite number ≥ 0"))
    }
}

/// Deserialises an env's config table, keeping serde's message (it names an unknown field and the
/// known ones); a bad value is attributed to its key by parsing each key on its own.
pub(crate) fn parse<T: DeserializeOwned>(params: &toml::Table) -> Result<T, EnvError> {
    let parse = |table: toml::Table| {
        toml::Value::Table(table)
            .try_into::<T>()
            .map_err(|e| e.message().trim().to_string())
    };
    let message = match parse(params.clone()) {
        Ok(config) => return Ok(config),
        Err(message) => message,
    };
    // serde names an unknown key in backticks ("unknown field `mass`, expected one of ...")
    if let Some(name) = message
        .split('`')
        .nth(1)
        .filter(|n| params.contains_key(*n))
    {
        return Err(config_error(
            name,
            &params[name],
            format!("a known field ({message})"),
        ));
    }
    // a bad value's message does not name its key: find the key that fails on its own
    for (key, value) in params {
        let single: toml::Table = [(key.clone(), value.clone())].into_iter().collect();
        if let Err(key_message) = parse(single) {
            return Err(config_error(
                key,
                value,
                format!("a valid value ({key_message})"),
            ));
        }
    }
    Err(config_error("(env table)", "-", message))
}
