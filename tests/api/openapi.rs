//! The OpenAPI document and the router list the same routes.

use std::path::Path;

/// Every route of the router is in `api/openapi.yaml` and vice versa (line scan of `paths:`).
#[test]
fn openapi_lists_exactly_the_routes_of_the_router() {
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("api/openapi.yaml"))
            .unwrap();
    let mut in_paths = false;
    let mut path = String::new();
    let mut spec = std::collections::BTreeSet::new();
    for line in text.lines() {
        if !line.starts_with(' ') && !line.trim().is_empty() {
            in_paths = line.trim_end() == "paths:";
            continue;
        }
        if !in_paths {
            continue;
        }
        if let Some(p) = line
            .strip_prefix("  /")
            .or_else(|| line.strip_prefix("  '/"))
        {
            // Paths with a ':' are quoted: `'/v1/calibrations:import':`.
            let p = p.trim_end().strip_suffix(':').unwrap_or(p);
            path = format!("/{}", p.trim_end_matches('\''));
        } else if let Some(m) = line.strip_prefix("    ") {
            let m = m.trim_end().trim_end_matches(':');
            if ["get", "post", "put", "delete", "patch"].contains(&m) {
                spec.insert((m.to_uppercase(), path.clone()));
            }
        }
    }
    let routes: std::collections::BTreeSet<(String, String)> = ckm::service::ROUTES
        .iter()
        .map(|(m, p)| (m.to_string(), p.to_string()))
        .collect();
    assert_eq!(spec, routes);
}
