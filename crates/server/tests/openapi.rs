//! The OpenAPI document against what the handlers answer (scripts/schemathesis checks it over a
//! live server; these are its cheap, always-run part).

use serde_json::Value;

fn document() -> Value {
    serde_json::to_value(polab_server::openapi()).expect("the document is JSON")
}

/// Every operation of the document: its path, method and description.
fn operations(doc: &Value) -> Vec<(String, String, Value)> {
    let paths = doc["paths"].as_object().expect("paths");
    paths
        .iter()
        .flat_map(|(path, item)| {
            let item = item.as_object().expect("a path item");
            item.iter()
                .map(move |(method, op)| (path.clone(), method.clone(), op.clone()))
        })
        .collect()
}

#[test]
fn every_operation_lists_the_errors_it_can_answer_each_with_the_error_body() {
    let doc = document();
    for (path, method, op) in operations(&doc) {
        let responses = op["responses"].as_object().expect("responses");
        let params = op["parameters"].as_array().cloned().unwrap_or_default();
        let token_needed = op["security"].as_array().is_some_and(|s| {
            !s.iter()
                .any(|r| r.as_object().is_some_and(|r| r.is_empty()))
        });
        let mut needed = vec!["500"];
        if path.contains('{') {
            needed.extend(["400", "404"]);
        }
        match op["requestBody"]["content"].as_object() {
            Some(content) if content.contains_key("application/json") => {
                needed.extend(["400", "413", "415", "422"]);
            }
            // An artifact streams in, unbounded, as bytes that must match their hash.
            Some(_) => needed.extend(["400", "422"]),
            None => {}
        }
        if params.iter().any(|p| p["in"] == "query") {
            needed.extend(["400", "422"]);
        }
        if token_needed {
            needed.extend(["401", "403"]);
        } else if !matches!(path.as_str(), "/api/health" | "/api/vocabulary") {
            // A read takes an optional token; a bad one is refused. These two read no token.
            needed.push("401");
        }
        for status in needed {
            assert!(
                responses.contains_key(status),
                "{method} {path} documents {status}"
            );
        }
        for (status, response) in responses {
            if status.starts_with('2') {
                continue;
            }
            assert_eq!(
                response["content"]["application/json"]["schema"]["$ref"],
                "#/components/schemas/ErrorBody",
                "{method} {path}: {status} answers an ErrorBody"
            );
        }
    }
}

#[test]
fn query_parameters_are_in_the_query_and_the_metric_is_required() {
    let doc = document();
    for (path, method, op) in operations(&doc) {
        for param in op["parameters"].as_array().cloned().unwrap_or_default() {
            let name = param["name"].as_str().expect("a name");
            let in_path = path.contains(&format!("{{{name}}}"));
            // The stream's resumption is the header that Server-Sent Events define.
            let place = match name {
                _ if in_path => "path",
                "Last-Event-ID" => "header",
                _ => "query",
            };
            assert_eq!(
                param["in"], place,
                "{method} {path}: `{name}` in the {place}"
            );
            let upload = method == "post" && path.ends_with("/artifacts");
            let required = in_path
                || name == "metric"
                || (path.ends_with("/series") && name == "name")
                || upload;
            assert_eq!(
                param["required"],
                Value::Bool(required),
                "{method} {path}: `{name}` required: {required}"
            );
        }
    }
    let limit = &doc["paths"]["/api/executions"]["get"]["parameters"]
        .as_array()
        .expect("parameters")
        .iter()
        .find(|p| p["name"] == "limit")
        .expect("a limit")["schema"];
    assert_eq!(
        limit["maximum"],
        polab_api::MAX_PAGE,
        "the page size's bound is stated"
    );
    let sort = &doc["paths"]["/api/executions"]["get"]["parameters"]
        .as_array()
        .expect("parameters")
        .iter()
        .find(|p| p["name"] == "sort")
        .expect("a sort")["schema"];
    assert_eq!(
        sort["pattern"],
        format!("^-?({}|metric\\..+)$", polab_api::SORT_KEYS.join("|")),
        "the sort keys are the store's, and its results' figures"
    );
}
