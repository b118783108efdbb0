//! Environment kinds (entry points): a parameter struct and the function that builds an
//! environment from an [`EnvSpec`]. The native kinds and the bridge's define theirs here; the
//! registry above them holds kinds by name.

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::env::Env;
use crate::error::{EnvError, ParamError};
use crate::spec::{EnvSpec, Params};

/// How a kind builds an environment from a spec and its parsed parameters; an `Err` says which
/// parameter value is refused and why.
pub type BuildFn<P> = fn(&EnvSpec, P) -> Result<Box<dyn Env>, ParamError>;

/// How an external kind builds an environment; its errors are returned as they are, since they
/// need not be about the parameters (a missing interpreter, say).
pub type ExternalBuildFn<P> = fn(&EnvSpec, P) -> Result<Box<dyn Env>, EnvError>;

/// Both take the kind's defaults, which the spec's parameters are laid over.
type Builder = Box<dyn Fn(&EnvSpec, &Params) -> Result<Box<dyn Env>, EnvError> + Send + Sync>;
type Checker = Box<dyn Fn(&EnvSpec, &Params) -> Result<(), EnvError> + Send + Sync>;

/// An environment kind: a parameter struct and the function that builds the environment.
pub struct Kind {
    name: &'static str,
    summary: &'static str,
    defaults: Params,
    /// What registering an id runs to refuse invalid parameters.
    check: Checker,
    build: Builder,
}

impl std::fmt::Debug for Kind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Kind")
            .field("name", &self.name)
            .field("defaults", &self.defaults)
            .finish()
    }
}

/// The parameters of `spec` laid over `defaults`, as `P`, after the checks every kind shares.
fn parse<P: DeserializeOwned>(spec: &EnvSpec, defaults: &Params) -> Result<P, EnvError> {
    let invalid = |error: ParamError| EnvError::InvalidParams {
        id: spec.id.clone(),
        error,
    };
    if spec.seq_length == 0 {
        return Err(invalid(ParamError::invalid(
            "seq_length",
            "must be at least 1",
        )));
    }
    if spec.max_episode_steps == Some(0) {
        return Err(invalid(ParamError::invalid(
            "max_episode_steps",
            "must be at least 1",
        )));
    }
    if let Some(name) = spec
        .params
        .keys()
        .find(|name| !defaults.contains_key(*name))
    {
        return Err(invalid(ParamError::Unknown {
            name: name.clone(),
            known: field_names::<P>().unwrap_or_else(|| defaults.keys().cloned().collect()),
        }));
    }
    let over_defaults = |params: &Params| {
        let mut merged = defaults.clone();
        merged.extend(params.iter().map(|(k, v)| (k.clone(), v.clone())));
        serde_json::from_value::<P>(serde_json::Value::Object(merged))
    };
    over_defaults(&spec.params).map_err(|whole| {
        // Serde's message names the value, not the field: find the parameter it refuses.
        let blamed = spec.params.iter().find_map(|(name, value)| {
            let alone = Params::from_iter([(name.clone(), value.clone())]);
            over_defaults(&alone).err().map(|e| (name.clone(), e))
        });
        let (name, error) = blamed.unwrap_or_else(|| ("params".to_owned(), whole));
        invalid(ParamError::Type {
            name,
            message: error.to_string(),
        })
    })
}

/// `P`'s fields in the order it declares them, as its derived `Deserialize` tells serde; `None`
/// where it does not (a map, say). So an unknown parameter's message lists them as serde did.
fn field_names<P: DeserializeOwned>() -> Option<Vec<String>> {
    let mut names = None;
    // The deserializer fails by design once it has the names.
    let _ = P::deserialize(FieldNames(&mut names));
    names.map(|names| names.iter().map(|n| n.to_string()).collect())
}

/// A deserializer that records the field names a struct asks for, and gives it nothing.
struct FieldNames<'a>(&'a mut Option<&'static [&'static str]>);

impl<'de> serde::Deserializer<'de> for FieldNames<'_> {
    type Error = serde::de::value::Error;

    fn deserialize_any<V: serde::de::Visitor<'de>>(self, _: V) -> Result<V::Value, Self::Error> {
        Err(serde::de::Error::custom("not a struct"))
    }

    fn deserialize_struct<V: serde::de::Visitor<'de>>(
        self,
        _name: &'static str,
        fields: &'static [&'static str],
        _visitor: V,
    ) -> Result<V::Value, Self::Error> {
        *self.0 = Some(fields);
        Err(serde::de::Error::custom(
            "only the field names were asked for",
        ))
    }

    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf
        option unit unit_struct newtype_struct seq tuple tuple_struct map enum identifier
        ignored_any
    }
}

fn defaults<P: Default + Serialize>() -> Params {
    match serde_json::to_value(P::default()) {
        Ok(serde_json::Value::Object(map)) => map,
        _ => Params::new(),
    }
}

impl Kind {
    /// A kind whose parameters deserialize into `P` (unknown fields rejected, missing ones from
    /// `P::default()`), built by `build`, which may refuse a value with an error naming it.
    /// Registering an id builds it once, so every refusal shows at registration.
    pub fn new<P>(name: &'static str, summary: &'static str, build: BuildFn<P>) -> Self
    where
        P: Default + Serialize + DeserializeOwned + 'static,
    {
        let make = move |spec: &EnvSpec, defaults: &Params| {
            let params: P = parse(spec, defaults)?;
            build(spec, params).map_err(|error| EnvError::InvalidParams {
                id: spec.id.clone(),
                error,
            })
        };
        Self {
            name,
            summary,
            defaults: defaults::<P>(),
            check: Box::new(move |spec, defaults| make(spec, defaults).map(drop)),
            build: Box::new(make),
        }
    }

    /// A kind whose environments live outside this process (the Gymnasium bridge), so building
    /// one is costly and can fail for reasons other than its parameters. Registering an id only
    /// parses its parameters and runs `check`, which may refuse a value with an error naming
    /// it; `build`'s errors are returned as they are.
    pub fn external<P>(
        name: &'static str,
        summary: &'static str,
        check: fn(&P) -> Result<(), ParamError>,
        build: ExternalBuildFn<P>,
    ) -> Self
    where
        P: Default + Serialize + DeserializeOwned + 'static,
    {
        let parse_checked = move |spec: &EnvSpec, defaults: &Params| -> Result<P, EnvError> {
            let params: P = parse(spec, defaults)?;
            check(&params).map_err(|error| EnvError::InvalidParams {
                id: spec.id.clone(),
                error,
            })?;
            Ok(params)
        };
        Self {
            name,
            summary,
            defaults: defaults::<P>(),
            check: Box::new(move |spec, defaults| parse_checked(spec, defaults).map(drop)),
            build: Box::new(move |spec, defaults| build(spec, parse_checked(spec, defaults)?)),
        }
    }

    /// The kind's name, used in [`EnvSpec::kind`].
    pub fn name(&self) -> &'static str {
        self.name
    }

    /// One line on what the kind simulates.
    pub fn summary(&self) -> &'static str {
        self.summary
    }

    /// The parameters and their default values.
    pub fn defaults(&self) -> &Params {
        &self.defaults
    }

    /// Refuses a spec whose parameters this kind does not accept, without starting anything
    /// costly: a native environment is built once, a bridged one only has its parameters
    /// checked. `spec.kind` is not looked at.
    pub fn check(&self, spec: &EnvSpec) -> Result<(), EnvError> {
        (self.check)(spec, &self.defaults)
    }

    /// Builds the environment `spec` describes with this kind; `spec.kind` is not looked at.
    pub fn build(&self, spec: &EnvSpec) -> Result<Box<dyn Env>, EnvError> {
        (self.build)(spec, &self.defaults)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A parameter struct without `#[serde(default)]`: the kind's defaults fill it in.
    #[derive(Debug, PartialEq, Serialize, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Sizes {
        width: f64,
        depth: usize,
    }

    impl Default for Sizes {
        fn default() -> Self {
            Self {
                width: 1.5,
                depth: 3,
            }
        }
    }

    fn parsed(params: serde_json::Value) -> Result<Sizes, EnvError> {
        let serde_json::Value::Object(params) = params else {
            panic!("parameters are an object");
        };
        let spec = EnvSpec {
            params,
            ..EnvSpec::new("Sizes-v0", "sizes", 1)
        };
        parse(&spec, &defaults::<Sizes>())
    }

    fn refused(params: serde_json::Value) -> ParamError {
        match parsed(params) {
            Err(EnvError::InvalidParams { id, error }) => {
                assert_eq!(id, "Sizes-v0");
                error
            }
            other => panic!("expected InvalidParams, got {other:?}"),
        }
    }

    #[test]
    fn parameters_left_out_take_the_kinds_defaults() {
        let sizes = parsed(serde_json::json!({"depth": 7})).expect("valid");
        assert_eq!(
            sizes,
            Sizes {
                width: 1.5,
                depth: 7
            }
        );
    }

    #[test]
    fn an_unknown_parameter_is_refused_with_the_kinds_parameters_in_declaration_order() {
        assert_eq!(
            refused(serde_json::json!({"depth": 7, "widht": 2.0})),
            ParamError::Unknown {
                name: "widht".into(),
                known: vec!["width".into(), "depth".into()],
            }
        );
    }

    #[test]
    fn an_unknown_parameter_reads_as_serde_refuses_it() {
        let typo = serde_json::json!({"width": 2.0, "depth": 1, "widht": 2.0});
        let serde_says = serde_json::from_value::<Sizes>(typo.clone()).expect_err("unknown field");
        assert_eq!(refused(typo).to_string(), serde_says.to_string());
    }

    #[test]
    fn a_value_of_the_wrong_type_is_refused_naming_its_parameter() {
        let error = refused(serde_json::json!({"width": 2.0, "depth": -1}));
        assert!(
            matches!(&error, ParamError::Type { name, .. } if name == "depth"),
            "{error:?}"
        );
        assert!(
            error.to_string().starts_with("depth: invalid value"),
            "{error}"
        );
    }
}
