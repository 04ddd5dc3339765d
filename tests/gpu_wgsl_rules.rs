//! The kernels never branch on uniform values alone (shaders/physics.wgsl's header): Mesa's
//! lavapipe (22.x, the software adapter CI and laptops run) inlines the uniforms that decide an
//! `if` into a freshly compiled shader at every dispatch whenever that shrinks the shader enough,
//! and never frees it. A `residual_fade_speed` term beside such a branch made each step an LLVM
//! compile and leaked about 0.3 MB per step (`cspr bench env`: 4.7e3 env steps/s instead of
//! 9.1e4). Choices fixed per config are pipeline constants (`override`), numbers are read through
//! `select`.
//!
//! The check parses the program with naga (wgpu's own front end) and follows every value to its
//! sources: literals and pipeline constants are fixed, the `prm` uniform is uniform, everything
//! else (invocation ids, storage buffers) varies; function arguments, results and local variables
//! take what flows into them, to a fixed point over the call graph. An `if`, `switch` or
//! `break if` whose condition is uniform and not fixed is a defect.
use cspr::env::gpu::program::shader_source;
use wgpu::naga;
use naga::{AddressSpace, Block, Expression, Function, Handle, Module, Statement};

/// How a value depends on the dispatch: a lattice, joined by `max`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Dep {
    /// Literals and pipeline constants (folded before the driver sees the shader).
    Fixed,
    /// Uniform values (and fixed ones) only: what lavapipe inlines.
    Uniform,
    /// Anything that differs between invocations or is written by kernels.
    Varying,
}

/// What is known of one function: its arguments', locals' and result's dependence.
#[derive(Clone, Default, PartialEq)]
struct Facts {
    args: Vec<Option<Dep>>,
    locals: Vec<Option<Dep>>,
    result: Option<Dep>,
}

fn join(a: Option<Dep>, b: Option<Dep>) -> Option<Dep> {
    a.max(b)
}

struct Analysis<'m> {
    module: &'m Module,
    /// Module functions by handle index, then entry points.
    facts: Vec<Facts>,
}

impl<'m> Analysis<'m> {
    fn functions(&self) -> Vec<(usize, &'m Function, String)> {
        let m = self.module;
        let mut out: Vec<_> = m.functions.iter().enumerate().map(|(i, (_, f))| (i, f, f.name.clone().unwrap_or_default())).collect();
        let base = m.functions.len();
        out.extend(m.entry_points.iter().enumerate().map(|(i, e)| (base + i, &e.function, e.name.clone())));
        out
    }

    /// The dependence of expression `h` of function `fi` (None: nothing known to flow in yet).
    fn dep(&self, fi: usize, f: &Function, h: Handle<Expression>) -> Option<Dep> {
        let d = |e: Handle<Expression>| self.dep(fi, f, e);
        let all = |es: &[Handle<Expression>]| es.iter().fold(Some(Dep::Fixed), |acc, &e| join(acc, d(e)));
        match &f.expressions[h] {
            Expression::Literal(_) | Expression::Constant(_) | Expression::Override(_) | Expression::ZeroValue(_) => Some(Dep::Fixed),
            Expression::GlobalVariable(g) => Some(match self.module.global_variables[*g].space {
                AddressSpace::Uniform => Dep::Uniform,
                _ => Dep::Varying,
            }),
            Expression::LocalVariable(l) => self.facts[fi].locals[l.index()],
            Expression::FunctionArgument(i) => self.facts[fi].args[*i as usize],
            Expression::CallResult(g) => self.facts[g.index()].result,
            Expression::Load { pointer } => d(*pointer),
            Expression::AccessIndex { base, .. } => d(*base),
            Expression::Access { base, index } => all(&[*base, *index]),
            Expression::Compose { components, .. } => all(components),
            Expression::Splat { value, .. } => d(*value),
            Expression::Swizzle { vector, .. } => d(*vector),
            Expression::Unary { expr, .. } | Expression::As { expr, .. } => d(*expr),
            Expression::Relational { argument, .. } => d(*argument),
            Expression::Binary { left, right, .. } => all(&[*left, *right]),
            Expression::Select { condition, accept, reject } => all(&[*condition, *accept, *reject]),
            Expression::Math { arg, arg1, arg2, arg3, .. } => {
                let rest: Vec<_> = [arg1, arg2, arg3].into_iter().flatten().copied().collect();
                join(d(*arg), all(&rest))
            }
            _ => Some(Dep::Varying),
        }
    }

    /// The local variable a pointer expression stores into, if any.
    fn local_of(f: &Function, mut p: Handle<Expression>) -> Option<usize> {
        loop {
            match &f.expressions[p] {
                Expression::LocalVariable(l) => return Some(l.index()),
                Expression::AccessIndex { base, .. } | Expression::Access { base, .. } => p = *base,
                _ => return None,
            }
        }
    }

    /// One pass over `block` of function `fi`: facts flowing into callees, locals and the result
    /// are joined into `next`; conditions found are pushed to `conds`.
    fn walk(&self, fi: usize, f: &Function, block: &Block, next: &mut [Facts], conds: &mut Vec<(&'static str, Option<Dep>)>) {
        for st in block.iter() {
            match st {
                Statement::Block(b) => self.walk(fi, f, b, next, conds),
                Statement::If { condition, accept, reject } => {
                    conds.push(("if", self.dep(fi, f, *condition)));
                    self.walk(fi, f, accept, next, conds);
                    self.walk(fi, f, reject, next, conds);
                }
                Statement::Switch { selector, cases } => {
                    conds.push(("switch", self.dep(fi, f, *selector)));
                    for c in cases {
                        self.walk(fi, f, &c.body, next, conds);
                    }
                }
                Statement::Loop { body, continuing, break_if } => {
                    self.walk(fi, f, body, next, conds);
                    self.walk(fi, f, continuing, next, conds);
                    if let Some(c) = break_if {
                        conds.push(("break if", self.dep(fi, f, *c)));
                    }
                }
                Statement::Store { pointer, value } => {
                    if let Some(l) = Self::local_of(f, *pointer) {
                        next[fi].locals[l] = join(next[fi].locals[l], self.dep(fi, f, *value));
                    }
                }
                Statement::Call { function, arguments, .. } => {
                    for (i, a) in arguments.iter().enumerate() {
                        let callee = &mut next[function.index()].args[i];
                        *callee = join(*callee, self.dep(fi, f, *a));
                    }
                }
                Statement::Return { value: Some(v) } => next[fi].result = join(next[fi].result, self.dep(fi, f, *v)),
                _ => {}
            }
        }
    }

    /// Propagates facts until nothing changes (the lattice is finite, so this ends); the
    /// conditions of the last pass, which saw the settled facts, as (function, kind, dependence).
    fn settle(&mut self, funcs: &[(usize, &'m Function, String)]) -> Vec<(String, &'static str, Option<Dep>)> {
        loop {
            let mut next = self.facts.clone();
            let mut found = vec![];
            for (fi, f, name) in funcs {
                for (li, (_, l)) in f.local_variables.iter().enumerate() {
                    if let Some(init) = l.init {
                        next[*fi].locals[li] = join(next[*fi].locals[li], self.dep(*fi, f, init));
                    }
                }
                let mut conds = vec![];
                self.walk(*fi, f, &f.body, &mut next, &mut conds);
                found.extend(conds.into_iter().map(|(k, d)| (name.clone(), k, d)));
            }
            if next == self.facts {
                return found;
            }
            self.facts = next;
        }
    }

    /// Every `if` / `switch` / `break if` whose condition is uniform and not fixed, as
    /// "function: kind".
    fn uniform_branches(module: &'m Module) -> Vec<String> {
        let mut a = Analysis { module, facts: vec![] };
        let funcs = a.functions();
        a.facts = funcs
            .iter()
            .map(|(i, f, _)| Facts {
                // An entry point's arguments are builtins (invocation ids): they vary.
                args: vec![if *i >= module.functions.len() { Some(Dep::Varying) } else { None }; f.arguments.len()],
                // A `var` without an initializer starts as zero.
                locals: f.local_variables.iter().map(|(_, l)| if l.init.is_none() { Some(Dep::Fixed) } else { None }).collect(),
                result: None,
            })
            .collect();
        a.settle(&funcs);
        // A function nobody calls may be given anything.
        for facts in &mut a.facts {
            for arg in &mut facts.args {
                arg.get_or_insert(Dep::Varying);
            }
        }
        let found = a.settle(&funcs);
        found.into_iter().filter(|(_, _, d)| *d == Some(Dep::Uniform)).map(|(name, k, _)| format!("{name}: {k}")).collect()
    }
}

fn parse(src: &str) -> Module {
    naga::front::wgsl::parse_str(src).unwrap_or_else(|e| panic!("{}", e.emit_to_string(src)))
}

#[test]
fn no_kernel_branches_on_uniform_values_alone() {
    let found = Analysis::uniform_branches(&parse(&shader_source(None)));
    assert!(found.is_empty(), "the env's program branches on uniforms alone (use select or a pipeline constant): {found:?}");
    // The bench kernels (never in a training env) end their step loop at the uniform `aux`: a
    // trip count, which lavapipe tries once and drops (`cspr bench env` runs 1.1e7 kernel steps/s
    // with 32 envs at 100 steps per dispatch, which a compile per dispatch would cap near 3e5).
    // Nothing else there may.
    let found = Analysis::uniform_branches(&parse(&shader_source(Some(cspr::bench::env::BENCH_WGSL))));
    assert!(found.iter().all(|f| f == "bench_main: if"), "{found:?}");
}

#[test]
fn the_check_finds_uniform_branches_through_calls_locals_and_results() {
    let cases = [
        ("direct", "fn hazard(x: f32) -> f32 { if (prm.residual_fade > 0.0) { return x; } return 0.0; }", "hazard: if"),
        (
            "through an argument",
            "fn inner(d: f32) -> f32 { if (d > 0.0) { return 1.0; } return 0.0; }\nfn outer() -> f32 { return inner(prm.ref_time); }",
            "inner: if",
        ),
        ("through a result", "fn fade() -> f32 { return prm.residual_fade; }\nfn user() -> f32 { if (fade() > 0.0) { return 1.0; } return 0.0; }", "user: if"),
        ("through a local", "fn local_one() -> f32 { var f = 0.0; f = prm.residual_fade; if (f > 0.0) { return 1.0; } return 0.0; }", "local_one: if"),
    ];
    for (what, snippet, want) in cases {
        let found = Analysis::uniform_branches(&parse(&shader_source(Some(("hazard.wgsl", snippet)))));
        assert!(found.iter().any(|f| f == want), "{what}: {want} not found in {found:?}");
    }
    // A branch on a pipeline constant, or on a uniform beside the state, is not one.
    let fine = "fn fine(s: EnvState) -> f32 { if (RATE_PENALTY) { return 1.0; } if (s.p.x < prm.walls_lo.x) { return 2.0; } return 0.0; }";
    let found = Analysis::uniform_branches(&parse(&shader_source(Some(("fine.wgsl", fine)))));
    assert!(!found.iter().any(|f| f.starts_with("fine:")), "{found:?}");
}

#[test]
fn the_robot_kernel_branches_on_no_uniform_alone() {
    // shaders/robot.wgsl after allocation.wgsl, as GpuRobotEnv compiles them (limits, anchors and
    // gains from the uniform `rp`).
    let src = format!("{}\n{}", cspr::env::allocation::ALLOCATION_WGSL, cspr::env::gpu_robot::ROBOT_WGSL);
    let found = Analysis::uniform_branches(&parse(&src));
    assert!(found.is_empty(), "the robot program branches on uniforms alone (use select or a pipeline constant): {found:?}");
}

#[test]
fn the_platform_kernel_branches_on_no_uniform_alone() {
    // shaders/platform.wgsl after allocation.wgsl, as GpuPlatformEnv compiles them.
    let found = Analysis::uniform_branches(&parse(&cspr::env::gpu_platform::program()));
    assert!(found.is_empty(), "the platform program branches on uniforms alone (use select or a pipeline constant): {found:?}");
}
