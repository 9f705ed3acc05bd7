//! Dotted paths into TOML tables, written once for the topology's `--set key=value` and the
//! envs' config overrides: `a.b.c` names the key `c` of the table `b` of the table `a`.

/// Sets `value` at the dotted `path` of `table`, creating the tables along the way. A path with
/// an empty part, or one that runs through a value that is not a table, is refused with the
/// reason (nothing is changed then).
pub fn set(table: &mut toml::Table, path: &str, value: toml::Value) -> Result<(), String> {
    let parts: Vec<&str> = path.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(format!("key {path:?} has an empty part"));
    }
    let (last, along) = parts.split_last().expect("split yields one part at least");
    let mut current = table;
    for (i, part) in along.iter().enumerate() {
        if current.get(*part).is_some_and(|v| !v.is_table()) {
            let prefix = parts[..=i].join(".");
            return Err(format!("{prefix:?} is not a table"));
        }
        current = current
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .expect("checked to be a table");
    }
    current.insert(last.to_string(), value);
    Ok(())
}

/// Splits `key=value`: the value is read as TOML (number, bool, array, inline table, quoted
/// string) and falls back to a bare string, so `env.reward=arrival` needs no quotes.
pub fn parse_assignment(assignment: &str) -> Result<(&str, toml::Value), String> {
    let (key, raw) = assignment
        .split_once('=')
        .ok_or_else(|| "expected key=value".to_string())?;
    let value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut parsed) => parsed.remove("v").expect("the key just parsed"),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    Ok((key.trim(), value))
}

/// Every leaf of `table` as (dotted path, value), depth first; a table named in `atomic` (by its
/// dotted path) and an empty table count as leaves.
pub fn leaves(table: &toml::Table, atomic: &[&str]) -> Vec<(String, toml::Value)> {
    fn walk(
        table: &toml::Table,
        prefix: &str,
        atomic: &[&str],
        out: &mut Vec<(String, toml::Value)>,
    ) {
        for (key, value) in table {
            let path = match prefix {
                "" => key.clone(),
                _ => format!("{prefix}.{key}"),
            };
            match value {
                toml::Value::Table(t) if !t.is_empty() && !atomic.contains(&path.as_str()) => {
                    walk(t, &path, atomic, out)
                }
                _ => out.push((path, value.clone())),
            }
        }
    }
    let mut out = Vec::new();
    walk(table, "", atomic, &mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(text: &str) -> toml::Table {
        toml::from_str(text).unwrap()
    }

    #[test]
    fn set_creates_tables_and_replaces_a_leaf() {
        let mut t = table("[run]\nseed = 1");
        set(&mut t, "run.seed", 7.into()).unwrap();
        set(
            &mut t,
            "algorithm.critic.hidden",
            toml::Value::Array(vec![64.into()]),
        )
        .unwrap();
        assert_eq!(t["run"]["seed"].as_integer(), Some(7));
        assert_eq!(t["algorithm"]["critic"]["hidden"][0].as_integer(), Some(64));
    }

    #[test]
    fn set_refuses_a_path_through_a_value_and_an_empty_part_and_changes_nothing() {
        let mut t = table("[run]\nseed = 1");
        let before = t.clone();
        assert_eq!(
            set(&mut t, "run.seed.x", 2.into()).unwrap_err(),
            "\"run.seed\" is not a table"
        );
        assert!(set(&mut t, "run..seed", 2.into())
            .unwrap_err()
            .contains("empty part"));
        assert_eq!(t, before);
    }

    #[test]
    fn assignments_parse_as_toml_or_as_a_bare_string() {
        let (key, value) = parse_assignment(" learner.batch_size =128").unwrap();
        assert_eq!((key, value.as_integer()), ("learner.batch_size", Some(128)));
        assert_eq!(
            parse_assignment("env.reward=arrival").unwrap().1.as_str(),
            Some("arrival")
        );
        assert_eq!(
            parse_assignment("a=[1, 2]")
                .unwrap()
                .1
                .as_array()
                .map(Vec::len),
            Some(2)
        );
        assert_eq!(parse_assignment("a.b").unwrap_err(), "expected key=value");
    }

    #[test]
    fn leaves_walk_nested_tables_except_the_atomic_ones() {
        let t = table("a = 1\n[b]\nc = 2\n[b.range]\nx = [0, 1]\n[e]\n");
        let paths: Vec<String> = leaves(&t, &["b.range"])
            .into_iter()
            .map(|(p, _)| p)
            .collect();
        assert_eq!(paths, ["a", "b.c", "b.range", "e"]);
    }
}
