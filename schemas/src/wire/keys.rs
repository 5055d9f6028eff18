//! The zenoh key-expression layout, defined once.
//!
//! ```text
//! ccqd/env/<server_id>/spec     SpecRequest  -> ServerInfo
//! ccqd/env/<server_id>/open     OpenRequest  -> OpenReply
//! ccqd/env/<server_id>/reset    ResetRequest -> ResetReply
//! ccqd/env/<server_id>/step     StepRequest  -> StepReply
//! ccqd/env/<server_id>/close    CloseRequest -> CloseReply
//! ccqd/env/<server_id>/rollout  RolloutRequest -> RolloutReply
//! ccqd/alive/env/<server_id>    liveliness token of a running env server
//! ccqd/policy/<run_id>/list     ListRequest   -> ListReply
//! ccqd/policy/<run_id>/params   ParamsRequest -> ParamsReply
//! ccqd/policy/<run_id>/act      ActRequest    -> ActReply
//! ccqd/alive/policy/<run_id>    liveliness token of a policy service
//! ```
//!
//! `server_id` is one key chunk: letters, digits, `-`, `_` and `.`.

/// Prefix of every policy-service key.
pub const POLICY_PREFIX: &str = "ccqd/policy";
/// Prefix of policy-service liveliness tokens.
pub const POLICY_ALIVE_PREFIX: &str = "ccqd/alive/policy";

/// One policy-service operation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PolicyOp {
    List,
    Params,
    Act,
}

impl PolicyOp {
    pub const ALL: [PolicyOp; 3] = [PolicyOp::List, PolicyOp::Params, PolicyOp::Act];

    pub fn as_str(self) -> &'static str {
        match self {
            PolicyOp::List => "list",
            PolicyOp::Params => "params",
            PolicyOp::Act => "act",
        }
    }
}

/// `ccqd/policy/<run_id>/<op>` (`run_id` follows the server-id rules).
pub fn policy_op(run_id: &str, op: PolicyOp) -> String {
    format!("{POLICY_PREFIX}/{run_id}/{}", op.as_str())
}

/// `ccqd/alive/policy/<run_id>`.
pub fn policy_alive(run_id: &str) -> String {
    format!("{POLICY_ALIVE_PREFIX}/{run_id}")
}

/// Prefix of every env-server key.
pub const ENV_PREFIX: &str = "ccqd/env";
/// Prefix of env-server liveliness tokens.
pub const ENV_ALIVE_PREFIX: &str = "ccqd/alive/env";

/// One env-server operation; each has its own queryable.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum EnvOp {
    Spec,
    Open,
    Reset,
    Step,
    Close,
    Rollout,
}

impl EnvOp {
    pub const ALL: [EnvOp; 6] = [
        EnvOp::Spec,
        EnvOp::Open,
        EnvOp::Reset,
        EnvOp::Step,
        EnvOp::Close,
        EnvOp::Rollout,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            EnvOp::Spec => "spec",
            EnvOp::Open => "open",
            EnvOp::Reset => "reset",
            EnvOp::Step => "step",
            EnvOp::Close => "close",
            EnvOp::Rollout => "rollout",
        }
    }
}

/// `ccqd/env/<server_id>/<op>`.
pub fn env_op(server_id: &str, op: EnvOp) -> String {
    format!("{ENV_PREFIX}/{server_id}/{}", op.as_str())
}

/// `ccqd/env/*/spec`: a get on this reaches every env server.
pub fn env_spec_all() -> String {
    format!("{ENV_PREFIX}/*/spec")
}

/// `ccqd/alive/env/<server_id>`.
pub fn env_alive(server_id: &str) -> String {
    format!("{ENV_ALIVE_PREFIX}/{server_id}")
}

/// `ccqd/alive/env/*`: liveliness subscription for every env server.
pub fn env_alive_all() -> String {
    format!("{ENV_ALIVE_PREFIX}/*")
}

/// The server id at the end of a liveliness key, if it is one.
pub fn server_id_from_alive(key: &str) -> Option<&str> {
    key.strip_prefix(ENV_ALIVE_PREFIX)?
        .strip_prefix('/')
        .filter(|s| valid_server_id(s))
}

/// Is `id` usable as a server id (a single, non-wildcard key chunk)?
pub fn valid_server_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 128
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout() {
        assert_eq!(env_op("s1", EnvOp::Step), "ccqd/env/s1/step");
        assert_eq!(env_alive("s1"), "ccqd/alive/env/s1");
        assert_eq!(server_id_from_alive("ccqd/alive/env/s1"), Some("s1"));
        assert_eq!(server_id_from_alive("ccqd/alive/env/a/b"), None);
        assert!(!valid_server_id("a*b") && !valid_server_id("") && valid_server_id("host-1.x_2"));
    }
}
