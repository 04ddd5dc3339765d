//! `cspr bench sac`.
