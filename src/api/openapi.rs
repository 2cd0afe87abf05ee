//! What the OpenAPI 3.1 document of the API (`GET /api/v1/openapi.json`,
//! generated from the handlers' `#[utoipa::path]` annotations in
//! `api::ApiDoc`, never written by hand) is completed with: what every
//! route shares.
//!
//! - the answers any route can give besides its own ([`CommonResponses`]):
//!   `400` for a path or query that does not parse, `401` where a token is
//!   required, `404` for a job that does not exist, `413`/`415`/`422` for a
//!   request body, `421` for a foreign `Host`, `500`, and `503` (shutting
//!   down, or every connection busy), each an `ErrorBody` whose `error`
//!   lists the codes of that status;
//! - `application/octet-stream` beside every image answer, for clients
//!   that hand over bytes for that type only;
//! - bearer security on the reads too when `[server] auth_reads` is set, so
//!   the served document says what this daemon asks for, and the console's
//!   session cookie as the alternative wherever the token is asked for
//!   (with `403` on the writes, for a foreign `Origin`);
//! - every code of [`super::error::ERROR_CODES`] as the enum of `ErrorBody.error`.

use serde_json::{Value, json};
use utoipa::openapi::path::Operation;
use utoipa::openapi::security::SecurityRequirement;
use utoipa::openapi::{ContentBuilder, Ref, RefOr, ResponseBuilder};

use super::error::ERROR_CODES;

/// The bytes of a file (a raw frame, a slice, a mosaic): a binary string
/// in the document, so a generated client hands them over as a file.
#[derive(utoipa::ToSchema)]
#[schema(value_type = String, format = Binary)]
pub struct FileBytes(#[allow(dead_code)] Vec<u8>);

/// `ErrorBody.error` lists every code of [`ERROR_CODES`], each with its
/// status, so a client generated from the document knows them all.
pub struct ErrorCodes;

impl utoipa::Modify for ErrorCodes {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::schema::{ObjectBuilder, Schema, Type};
        let Some(RefOr::T(Schema::Object(body))) = openapi
            .components
            .as_mut()
            .and_then(|c| c.schemas.get_mut("ErrorBody"))
        else {
            return;
        };
        let listing: Vec<String> = ERROR_CODES
            .iter()
            .map(|c| format!("`{}` ({}): {}", c.code, c.status, c.meaning))
            .collect();
        let code = ObjectBuilder::new()
            .schema_type(Type::String)
            .description(Some(format!(
                "Stable machine-readable code; the HTTP status of the answer follows from it:\n\n- {}",
                listing.join("\n- ")
            )))
            .enum_values(Some(ERROR_CODES.iter().map(|c| c.code)))
            .build();
        body.properties.insert("error".into(), code.into());
    }
}

pub struct BearerAuth;

impl utoipa::Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{ApiKey, ApiKeyValue};
        use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
        // The console's sign-in cookie (`POST /api/v1/session`) is the
        // other way in: wherever the token is asked for, it will do.
        components.add_security_scheme(
            "session",
            SecurityScheme::ApiKey(ApiKey::Cookie(ApiKeyValue::with_description(
                crate::session::COOKIE,
                "the console's session, from `POST /api/v1/session`; a write on it must carry this daemon's `Origin`",
            ))),
        );
    }
}

/// Routes that answer without a token whatever `auth_reads` says.
const OPEN_ROUTES: [&str; 3] = [
    "/api/v1/healthz",
    "/api/v1/schemas/{name}",
    "/api/v1/session",
];

/// The answers every route shares (see the module documentation).
pub struct CommonResponses {
    /// Whether reads need the token (`[server] auth_reads`).
    pub auth_reads: bool,
}

impl CommonResponses {
    /// Adds the shared answers (and the reads' security) to every operation.
    pub fn apply(&self, doc: &mut utoipa::openapi::OpenApi) {
        for (path, item) in doc.paths.paths.iter_mut() {
            let has_path_params = path.contains('{');
            let open = OPEN_ROUTES.contains(&path.as_str());
            let operations = [
                (false, item.get.as_mut()),
                (true, item.post.as_mut()),
                (true, item.put.as_mut()),
                (true, item.delete.as_mut()),
                (true, item.patch.as_mut()),
            ];
            for (mutating, op) in operations {
                let Some(op) = op else { continue };
                if !mutating && self.auth_reads && !open {
                    op.security = Some(vec![SecurityRequirement::new(
                        "bearer",
                        Vec::<String>::new(),
                    )]);
                }
                let secured = op.security.as_ref().is_some_and(|s| !s.is_empty());
                if secured && let Some(requirements) = op.security.as_mut() {
                    requirements.push(SecurityRequirement::new("session", Vec::<String>::new()));
                }
                let has_body = op.request_body.is_some();
                let mut statuses = vec![400, 421, 500, 503];
                if secured {
                    statuses.push(401);
                }
                if secured && mutating {
                    // A write on the console's cookie from another page.
                    statuses.push(403);
                }
                if has_path_params {
                    statuses.push(404);
                }
                if has_body {
                    statuses.extend([413, 415, 422]);
                }
                for status in statuses {
                    add_error_response(op, status);
                }
                offer_bytes(op);
            }
        }
    }
}

/// Every image answer (`image/tiff`, `image/png`) is declared as
/// `application/octet-stream` too: generic clients (openapi-python-client,
/// many others) hand over bytes only for that type. The answer's own
/// `Content-Type` stays the image type, which is also declared.
fn offer_bytes(op: &mut Operation) {
    for response in op.responses.responses.values_mut() {
        let RefOr::T(response) = response else {
            continue;
        };
        let image = response
            .content
            .iter()
            .find(|(kind, _)| kind.starts_with("image/"))
            .map(|(_, content)| content.clone());
        if let Some(content) = image {
            response
                .content
                .entry("application/octet-stream".to_string())
                .or_insert(content);
        }
    }
    // Files are served with ranges and conditional requests (ServeFile).
    let file = op
        .responses
        .responses
        .get("200")
        .and_then(|r| match r {
            RefOr::T(r) => Some(r.content.clone()),
            RefOr::Ref(_) => None,
        })
        .filter(|c| c.contains_key("application/octet-stream"));
    if let Some(content) = file {
        let mut partial = ResponseBuilder::new()
            .description("the requested `Range` of the file")
            .build();
        partial.content = content;
        let responses = &mut op.responses.responses;
        responses.entry("206".into()).or_insert(RefOr::T(partial));
        responses.entry("304".into()).or_insert(RefOr::T(
            ResponseBuilder::new()
                .description("not modified: `If-None-Match` lists its `ETag`, or it is unchanged since `If-Modified-Since`")
                .build(),
        ));
        responses.entry("416".into()).or_insert(RefOr::T(
            ResponseBuilder::new()
                .description("the `Range` is outside the file")
                .build(),
        ));
    }
}

/// Adds `status` with an `ErrorBody` to `op` unless it declares it already.
fn add_error_response(op: &mut Operation, status: u16) {
    let key = status.to_string();
    if op.responses.responses.contains_key(&key) {
        return;
    }
    op.responses
        .responses
        .insert(key, RefOr::T(error_response(status)));
}

/// A response of `status` whose body is an `ErrorBody`, described by the
/// codes that answer with it.
fn error_response(status: u16) -> utoipa::openapi::Response {
    let codes: Vec<String> = ERROR_CODES
        .iter()
        .filter(|c| c.status == status)
        .map(|c| format!("`{}`", c.code))
        .collect();
    let description = if codes.is_empty() {
        "an error (see `ErrorBody`)".to_string()
    } else {
        format!("an error: {}", codes.join(", "))
    };
    ResponseBuilder::new()
        .description(description)
        .content(
            "application/json",
            ContentBuilder::new()
                .schema(Some(Ref::from_schema_name("ErrorBody")))
                .build(),
        )
        .build()
}

/// What the request schemas' limits depend on besides the code's constants:
/// this rig and this daemon's defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RequestLimits {
    /// The largest pitch the projector holds (half its shorter side, at
    /// most the plan's 1024 px).
    pub max_pitch_px: u32,
    /// Phases per pitch when a request gives none (`[capture] phases`).
    pub default_phases: u32,
    /// The most tiles of a scan (`[scan] max_tiles`).
    pub max_tiles: u32,
}

/// The request schemas with every limit the handlers check, taken from the
/// same constants the checks use, so that a request the document allows is
/// one the daemon takes, and one it forbids is refused (what schemathesis'
/// positive and negative checks hold it to):
///
/// - ranges, lengths, enums and patterns of single fields;
/// - the one rule across fields, a pitch of at least as many pixels as
///   there are phases, as JSON Schema `if`/`then` per phase count (absent
///   `phases` means `default_phases`);
/// - a scan's tile capture: a capture request without `label` and `solve`
///   (`TileCaptureRequest`);
/// - no unknown field in a test pattern's variants (`TestPattern`).
///
/// utoipa's attributes take literals only; these limits are constants of
/// the plan and of this rig, so they are written into the generated
/// document here rather than copied into attributes by hand.
pub fn constrain_requests(doc: &mut Value, limits: RequestLimits) {
    use crate::scan::plan::MAX_OVERLAP;
    use crate::sequencer::plan::{
        EXPOSURE_RANGE_US, GAIN_RANGE, MAX_DEPTHS, MAX_PITCHES, MIN_PITCH_PX, PHASES_RANGE,
        label_pattern,
    };
    let Some(schemas) = doc
        .pointer_mut("/components/schemas")
        .and_then(Value::as_object_mut)
    else {
        return;
    };
    let label =
        json!({"maxLength": crate::sequencer::plan::MAX_LABEL_CHARS, "pattern": label_pattern()});
    merge(
        schemas,
        "CaptureRequest",
        &[
            (
                "pitches",
                json!({"minItems": 1, "maxItems": MAX_PITCHES, "uniqueItems": true,
                       "items": {"minimum": MIN_PITCH_PX, "maximum": limits.max_pitch_px}}),
            ),
            (
                "phases",
                json!({"minimum": PHASES_RANGE.0, "maximum": PHASES_RANGE.1}),
            ),
            (
                "exposure_us",
                json!({"minimum": EXPOSURE_RANGE_US.0, "maximum": EXPOSURE_RANGE_US.1}),
            ),
            (
                "gain",
                json!({"minimum": GAIN_RANGE.0, "maximum": GAIN_RANGE.1}),
            ),
            ("label", label.clone()),
        ],
    );
    if let Some(capture) = schemas.get_mut("CaptureRequest") {
        capture["allOf"] = Value::Array(pitch_at_least_phases(limits));
    }
    merge(
        schemas,
        "SolveRequest",
        &[
            (
                "depths",
                json!({"minItems": 1, "maxItems": MAX_DEPTHS,
                       "items": {"exclusiveMinimum": 1.0, "maximum": 1000.0}}),
            ),
            (
                "lambda",
                json!({"exclusiveMinimum": 0.0, "exclusiveMaximum": 1.0}),
            ),
            ("method", json!({"enum": ["model", "hfi", null]})),
            ("select", json!({"enum": ["model", "paper", null]})),
            ("medium", json!({"enum": ["given", "fit", null]})),
        ],
    );
    // A fitted medium selects the depths itself: `fit` never with `depths`.
    // `medium_parameters` is a `Medium` (solver/src/psf.rs; `Medium::validate`
    // holds the same domains).
    if let Some(solve) = schemas.get_mut("SolveRequest") {
        solve["allOf"] = json!([{
            "if": {"properties": {"medium": {"const": "fit"}}, "required": ["medium"]},
            "then": {"properties": {"depths": {"type": "null"}}},
        }]);
        if let Some(p) = solve.pointer_mut("/properties/medium_parameters") {
            let description = p.get("description").cloned();
            *p = json!({"oneOf": [{"type": "null"}, {"$ref": "#/components/schemas/Medium"}]});
            if let Some(d) = description {
                p["description"] = d;
            }
        }
    }
    schemas.insert("Medium".into(), medium_schema());
    merge(
        schemas,
        "CalibrationRequest",
        &[
            (
                "kind",
                json!({"enum": ["align", "field", "response", "drift"]}),
            ),
            (
                "exposure_us",
                json!({"minimum": EXPOSURE_RANGE_US.0, "maximum": EXPOSURE_RANGE_US.1}),
            ),
            (
                "frames",
                json!({"minimum": 1, "maximum": crate::calibration::MAX_FIELD_FRAMES}),
            ),
        ],
    );
    merge(
        schemas,
        "Region",
        &[
            (
                "x",
                json!({"minItems": 2, "maxItems": 2, "uniqueItems": true}),
            ),
            (
                "y",
                json!({"minItems": 2, "maxItems": 2, "uniqueItems": true}),
            ),
        ],
    );
    merge(
        schemas,
        "ScanRequest",
        &[
            ("overlap", json!({"minimum": 0.0, "maximum": MAX_OVERLAP})),
            ("label", label),
            (
                "select_tiles",
                json!({"minimum": 1, "maximum": limits.max_tiles}),
            ),
        ],
    );
    // A test pattern is an internally tagged enum in the document, read
    // through a closed struct (`rig::TestPatternBody`, unknown fields
    // refused): utoipa closes a struct's schema but not an enum variant's.
    if let Some(variants) = schemas
        .get_mut("TestPattern")
        .and_then(|s| s.get_mut("oneOf"))
        .and_then(Value::as_array_mut)
    {
        for variant in variants {
            variant["additionalProperties"] = false.into();
        }
    }
    // A tile's capture: the capture request without the fields the scan
    // holds itself.
    if let Some(mut tile) = schemas.get("CaptureRequest").cloned() {
        if let Some(props) = tile.get_mut("properties").and_then(Value::as_object_mut) {
            props.remove("label");
            props.remove("solve");
        }
        tile["description"] =
            "A tile's capture: the fields of `CaptureRequest` but `label` and `solve` (the scan has its own).".into();
        schemas.insert("TileCaptureRequest".into(), tile);
        if let Some(capture) = schemas
            .get_mut("ScanRequest")
            .and_then(|s| s.pointer_mut("/properties/capture"))
        {
            *capture = json!({"oneOf": [{"type": "null"}, {"$ref": "#/components/schemas/TileCaptureRequest"}]});
        }
    }
}

/// The schema of a `lamina_solver::Medium` as a request carries it (every
/// field optional, unknown ones refused), with the domains
/// `Medium::validate` checks.
fn medium_schema() -> Value {
    let number = |extra: Value| {
        let mut n = json!({"type": "number"});
        for (k, v) in extra.as_object().into_iter().flatten() {
            n[k] = v.clone();
        }
        n
    };
    let growth = number(json!({"minimum": 0.0, "maximum": 4.0}));
    json!({
        "type": "object",
        "description": "A scattering medium: Eq. 4-5 with `q` and `sigma_per_px`, or (`psf_family`) a fitted core-tail PSF family; as `summary.json`'s `medium.parameters`.",
        "additionalProperties": false,
        "properties": {
            "q": number(json!({"exclusiveMinimum": -1.0, "exclusiveMaximum": 1.0, "description": "Forward-scattering q of Eq. 4 (default 0.9)."})),
            "sigma_per_px": number(json!({"minimum": 1e-3, "maximum": 1e3, "description": "Extinction per projector pixel, 1/px (default 4)."})),
            "psf_radius_px": {"type": "integer", "minimum": 1, "maximum": 256, "description": "Radius of the sampled kernel, px (default 32)."},
            "psf_normalization": {"enum": ["unit_sum", "none"]},
            "psf_family": {"oneOf": [
                {
                    "type": "object",
                    "description": "Eq. 4-5.",
                    "additionalProperties": false,
                    "required": ["kind"],
                    "properties": {"kind": {"const": "rte"}},
                },
                {
                    "type": "object",
                    "additionalProperties": false,
                    "required": ["kind", "core_px", "core_growth", "tail_px", "tail_growth", "tail_weight", "weight_growth"],
                    "properties": {
                        "kind": {"const": "core_tail"},
                        "core_px": number(json!({"exclusiveMinimum": 0.0, "maximum": 1e3})),
                        "core_growth": growth,
                        "tail_px": number(json!({"exclusiveMinimum": 0.0, "maximum": 1e3})),
                        "tail_growth": growth,
                        "tail_weight": number(json!({"minimum": 0.0, "exclusiveMaximum": 1.0})),
                        "weight_growth": growth,
                    },
                },
            ]},
        },
    })
}

/// `if phases = k then every pitch ≥ k`, for each phase count above the
/// smallest pitch, and the same for the default when `phases` is absent.
fn pitch_at_least_phases(limits: RequestLimits) -> Vec<Value> {
    use crate::sequencer::plan::{MIN_PITCH_PX, PHASES_RANGE};
    let at_least = |k: u32| json!({"properties": {"pitches": {"items": {"minimum": k}}}});
    let mut rules: Vec<Value> = (PHASES_RANGE.0..=PHASES_RANGE.1)
        .filter(|&k| k > MIN_PITCH_PX)
        .map(|k| {
            json!({
                "if": {"properties": {"phases": {"const": k}}, "required": ["phases"]},
                "then": at_least(k),
            })
        })
        .collect();
    if limits.default_phases > MIN_PITCH_PX {
        rules.push(json!({
            "if": {"not": {"required": ["phases"]}},
            "then": at_least(limits.default_phases),
        }));
    }
    rules
}

/// Merges each `(field, constraints)` into `schema`'s property `field`
/// (into its `items` too where the constraints have `items`).
fn merge(schemas: &mut serde_json::Map<String, Value>, schema: &str, fields: &[(&str, Value)]) {
    let Some(props) = schemas
        .get_mut(schema)
        .and_then(|s| s.get_mut("properties"))
        .and_then(Value::as_object_mut)
    else {
        return;
    };
    for (field, constraints) in fields {
        let (Some(target), Some(extra)) = (
            props.get_mut(*field).and_then(Value::as_object_mut),
            constraints.as_object(),
        ) else {
            continue;
        };
        for (k, v) in extra {
            match (k.as_str(), target.get_mut("items")) {
                ("items", Some(Value::Object(items))) => {
                    for (ik, iv) in v.as_object().into_iter().flatten() {
                        items.insert(ik.clone(), iv.clone());
                    }
                }
                _ => {
                    target.insert(k.clone(), v.clone());
                }
            }
        }
    }
}
